"""Preprocessed scenes on disk: one ``.npz`` per ``SceneInputs``, read back per batch.

A split of 2,000 preprocessed scenes plus their stage-1 outputs does not fit beside a training run when
every scene is held in memory. ``prepare_cached`` writes each scene once into a cache folder and returns a
``SceneCache``: a sequence (``len``, ``cache[i]`` -> ``SceneInputs``, ``cache[a:b]`` -> a ``SceneCache``)
that the training loops index like a list, so only the current batch is loaded. The small per-scene arrays
whole-split code reads (ground truth, focal history, ids) are kept in memory (``summaries``).
``RowStore`` holds the stage-1 outputs of such a split in a temporary file instead of a dict.

Layout (``root`` e.g. ``<data>/scene_cache``)::

    <root>/<key>/scene_00000.npz ...   one SceneInputs each (pickle-free, exact round trip)
    <root>/<key>/index.npz             written last: which scenarios were kept, the skip counts, the
                                       small arrays of ``summaries``

``key`` (16 hex digits) hashes the preprocess config, ``t_f``, the scenarios' ``content_fingerprint`` and
the source of the preprocessing code, so another config, other data or other code gets another folder
and an existing folder is reused as it is. Every file is written to a temporary name and renamed into
place (``os.replace``), and the index comes last: a crash leaves no file that reads as valid, and a folder
without its index is rebuilt. A file that cannot be read raises a one-line ValueError naming it.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import asdict, fields
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy import sparse

from goirl_ref.irl.grid import Grid
from goirl_ref.scene.preprocess import SceneInputs
from goirl_ref.scene.provenance import code_fingerprint, content_fingerprint

CACHE_FORMAT = "goirl-ref-scene-cache-v1"
_READ_ERRORS = (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile, zlib.error)


# ------------------------------------------------------------------------------------- one scene file

def _encode(name: str, value, arrays: dict) -> str:
    """Put one SceneInputs field into ``arrays`` (npz members named ``name`` or ``name.part``); its kind."""
    if isinstance(value, str):
        arrays[name] = np.array(value)
        return "str"
    if isinstance(value, Grid):
        arrays[name] = np.array([value.height, value.width, value.resolution, *value.origin], dtype=np.float64)
        return "grid"
    if sparse.issparse(value):
        arrays.update({f"{name}.data": value.data, f"{name}.indices": value.indices,
                       f"{name}.indptr": value.indptr, f"{name}.shape": np.array(value.shape, np.int64)})
        return "csr"
    if isinstance(value, tuple) and all(sparse.issparse(m) for m in value):
        arrays[f"{name}.n"] = np.array(len(value), np.int64)
        for k, m in enumerate(value):
            _encode(f"{name}.{k}", m, arrays)
        return "csr_tuple"
    if isinstance(value, tuple):
        arrays[name] = np.array(value, dtype=np.int64)
        return "int_tuple"
    if isinstance(value, (int, np.integer)):
        arrays[name] = np.array(value, dtype=np.int64)
        return "int"
    if isinstance(value, (float, np.floating)):
        arrays[name] = np.array(value, dtype=np.float64)
        return "float"
    arrays[name] = np.asarray(value)
    return "array"


def _decode(data, name: str, kind: str):
    if kind == "str":
        return str(data[name])
    if kind == "grid":
        h, w, res, ox, oy = data[name]
        return Grid(int(h), int(w), float(res), (float(ox), float(oy)))
    if kind == "csr":
        return sparse.csr_matrix((data[f"{name}.data"], data[f"{name}.indices"], data[f"{name}.indptr"]),
                                 shape=tuple(int(n) for n in data[f"{name}.shape"]))
    if kind == "csr_tuple":
        return tuple(_decode(data, f"{name}.{k}", "csr") for k in range(int(data[f"{name}.n"])))
    if kind == "int_tuple":
        return tuple(int(v) for v in data[name])
    if kind == "int":
        return int(data[name])
    if kind == "float":
        return float(data[name])
    return data[name]


def _write_atomic(path: Path, arrays: dict) -> None:
    """``np.savez_compressed`` to a temporary name beside ``path``, flushed to disk, then renamed onto it."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as handle:
            np.savez_compressed(handle, **arrays)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def save_scene(scene: SceneInputs, path, key: str) -> Path:
    """Write one ``SceneInputs`` to ``path`` atomically (no pickle); ``load_scene(path, key)`` reads it back
    field for field, bit for bit (dtypes, CSR index arrays and tuples as they were)."""
    arrays, kinds = {}, {}
    for f in fields(SceneInputs):
        kinds[f.name] = _encode(f.name, getattr(scene, f.name), arrays)
    arrays.update(format=np.array(CACHE_FORMAT), key=np.array(key), kinds=np.array(json.dumps(kinds)))
    path = Path(path)
    _write_atomic(path, arrays)
    return path


def _open_checked(path: Path, key: str, what: str):
    """The loaded npz at ``path`` if it is a ``what`` file of this cache format and ``key``, else ValueError."""
    try:
        data = np.load(path, allow_pickle=False)
        stamp = (str(data["format"]), str(data["key"]))
    except _READ_ERRORS as err:
        raise ValueError(f"{path}: corrupt scene-cache {what} ({type(err).__name__}: {err}); delete it to "
                         f"rebuild the cache") from None
    if stamp != (CACHE_FORMAT, key):
        raise ValueError(f"{path}: scene-cache {what} of format {stamp[0]} and key {stamp[1]}, expected "
                         f"{CACHE_FORMAT} and {key}; delete it to rebuild the cache")
    return data


def load_scene(path, key: str) -> SceneInputs:
    """The ``SceneInputs`` of a ``save_scene`` file; ValueError naming the file when it is unreadable,
    truncated, of another cache key or missing a field."""
    path = Path(path)
    with _open_checked(path, key, "scene file") as data:
        try:
            kinds = json.loads(str(data["kinds"]))
            return SceneInputs(**{f.name: _decode(data, f.name, kinds[f.name]) for f in fields(SceneInputs)})
        except _READ_ERRORS as err:
            raise ValueError(f"{path}: corrupt scene-cache scene file ({type(err).__name__}: {err}); delete it "
                             f"to rebuild the cache") from None


# -------------------------------------------------------------------------------------- the sequence

class SceneSummary(NamedTuple):
    """The fields of a scene that whole-split code reads (``model.focal_future``, ``model.focal_history``,
    ``agent_history_valid[0]``, ``scenario_id``), with the SceneInputs names: ``agent_history`` (1, T_obs, 2)
    and ``agent_history_valid`` (1, T_obs) hold the focal row only; ``focal_future`` (t_f, 2) and
    ``focal_future_valid`` (t_f,) the first ``t_f`` steps."""
    scenario_id: str
    agent_history: np.ndarray
    agent_history_valid: np.ndarray
    focal_future: np.ndarray
    focal_future_valid: np.ndarray


SUMMARY_FIELDS = ("focal_history", "focal_history_valid", "focal_future", "focal_future_valid")


class SceneCache(Sequence):
    """Preprocessed scenes in a cache folder, loaded when indexed: ``len``, ``cache[i]`` -> SceneInputs
    (read from disk each time), ``cache[slice]`` / ``cache[int array]`` -> a SceneCache of those scenes.

    ``folder``: the cache folder; ``files``: one scene file per scene, in order; ``summary``: {name: (N, ...)}
    arrays of ``SUMMARY_FIELDS`` and ``scenario_id`` (N,) str, kept in memory."""

    def __init__(self, folder, key: str, files: list, summary: dict):
        self.folder, self.key, self.files, self.summary = Path(folder), key, list(files), summary

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i):
        if isinstance(i, slice) or (isinstance(i, (list, np.ndarray)) and np.ndim(i) == 1):
            rows = np.arange(len(self))[i]
            return SceneCache(self.folder, self.key, [self.files[r] for r in rows],
                              {k: v[rows] for k, v in self.summary.items()})
        return load_scene(self.files[i], self.key)        # IndexError past the end ends iteration

    def summaries(self) -> list:
        """One ``SceneSummary`` per scene, from memory."""
        s = self.summary
        return [SceneSummary(str(s["scenario_id"][i]), s["focal_history"][i][None], s["focal_history_valid"][i][None],
                             s["focal_future"][i], s["focal_future_valid"][i]) for i in range(len(self))]


def summaries(scenes) -> Sequence:
    """What whole-split code iterates: ``scenes.summaries()`` of a SceneCache (no scene is loaded), else
    ``scenes`` itself (a list of SceneInputs has every field a SceneSummary has)."""
    return scenes.summaries() if isinstance(scenes, SceneCache) else scenes


# ------------------------------------------------------------------------------------------ building

def cache_key(scenarios, config, fingerprint: str | None = None) -> str:
    """16 hex digits of sha256 over the cache format, ``config.preprocess``, ``config.stage2.t_f``, the
    scenarios' ``content_fingerprint`` (or the given ``fingerprint``) and the preprocessing source code."""
    from goirl_ref.irl import grid, quantize
    from goirl_ref.scene import geometry, preprocess, scenario
    code = code_fingerprint([sys.modules[__name__], grid, quantize, geometry, preprocess, scenario])
    record = {"format": CACHE_FORMAT, "preprocess": asdict(config.preprocess), "t_f": config.stage2.t_f,
              "data": fingerprint or content_fingerprint(scenarios), "code": code}
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()[:16]


def _scene_file(folder: Path, j: int) -> Path:
    return folder / f"scene_{j:05d}.npz"


def _read_index(folder: Path, key: str):
    with _open_checked(folder / "index.npz", key, "index") as data:
        try:
            n = int(data["n"])
            summary = {k: data[k] for k in ("scenario_id", *SUMMARY_FIELDS)}
            kept, skipped = data["kept"], json.loads(str(data["skipped"]))
        except _READ_ERRORS as err:
            raise ValueError(f"{folder / 'index.npz'}: corrupt scene-cache index ({type(err).__name__}: "
                             f"{err}); delete it to rebuild the cache") from None
    if any(len(v) != n for v in summary.values()) or len(kept) != n:
        raise ValueError(f"{folder / 'index.npz'}: corrupt scene-cache index (arrays of other lengths than "
                         f"n={n}); delete it to rebuild the cache")
    return SceneCache(folder, key, [_scene_file(folder, j) for j in range(n)], summary), kept, skipped


def _stack(name: str, values: list, folder: Path) -> np.ndarray:
    if len({np.shape(v) for v in values}) > 1:
        raise ValueError(f"prepare_cached: {name} differs in shape between scenes "
                         f"({sorted({np.shape(v) for v in values})}); {folder} caches one shape per split")
    return np.stack(values)


def prepare_cached(scenarios, config, root, prepare):
    """``prepare(scenarios, config)`` through the cache in ``root``: (SceneCache, kept scenarios, skipped).

    ``prepare``: the in-memory preprocessing (``experiments.prepare``), called one scenario at a time so
    only one preprocessed scene is in memory while the cache is built. A complete folder of the same key
    is read instead (its skip counts come from the index)."""
    scenarios = list(scenarios)
    key = cache_key(scenarios, config)
    folder = Path(root) / key
    if (folder / "index.npz").exists():
        cache, kept, skipped = _read_index(folder, key)
        return cache, [scenarios[int(i)] for i in kept], skipped
    folder.mkdir(parents=True, exist_ok=True)
    t_f = config.stage2.t_f
    kept_rows, skipped, small = [], {}, {k: [] for k in ("scenario_id", *SUMMARY_FIELDS)}
    for row, scenario in enumerate(scenarios):
        scenes, _, why = prepare([scenario], config)
        for reason, count in why.items():
            skipped[reason] = skipped.get(reason, 0) + count
        if not scenes:
            continue
        scene = scenes[0]
        save_scene(scene, _scene_file(folder, len(kept_rows)), key)
        kept_rows.append(row)
        for name, value in zip(small, (scene.scenario_id, scene.agent_history[0], scene.agent_history_valid[0],
                                       scene.focal_future[:t_f], scene.focal_future_valid[:t_f])):
            small[name].append(value)
    summary = {name: _stack(name, values, folder) if values else np.zeros(0) for name, values in small.items()}
    summary["scenario_id"] = np.array(small["scenario_id"], dtype=np.str_)
    _write_atomic(folder / "index.npz", {**summary, "format": np.array(CACHE_FORMAT), "key": np.array(key),
                                         "n": np.array(len(kept_rows)), "kept": np.array(kept_rows, np.int64),
                                         "skipped": np.array(json.dumps(skipped))})
    return (SceneCache(folder, key, [_scene_file(folder, j) for j in range(len(kept_rows))], summary),
            [scenarios[i] for i in kept_rows], skipped)


# ------------------------------------------------------------------------------- stage-1 rows on disk

class RowStore:
    """A dict-like ``{scene index: {name: row}}`` whose arrays live in an anonymous temporary file.

    ``store[i] = row`` appends every ndarray of ``row`` (and of the NamedTuples it holds, e.g.
    ``AgentContext``) to the file and keeps only (offset, dtype, shape) in memory; ``store[i]`` reads them
    back (``os.pread``: bit for bit, read-only arrays). Scalars stay in memory. The file has no name
    (``tempfile.TemporaryFile``), so it disappears with the process, crash or not; a forked child reads it
    too. ``folder``: where the file's disk space comes from (None: the system temp folder)."""

    def __init__(self, folder=None):
        if folder is not None:
            Path(folder).mkdir(parents=True, exist_ok=True)
        self._file = tempfile.TemporaryFile(prefix="stage1-rows-", dir=folder)
        self._end, self._where = 0, {}

    def _put(self, value):
        if isinstance(value, np.ndarray):
            data = np.ascontiguousarray(value).tobytes()
            os.pwrite(self._file.fileno(), data, self._end)
            self._end += len(data)
            return ("array", self._end - len(data), value.dtype.str, value.shape)
        if isinstance(value, tuple) and hasattr(value, "_fields"):
            return ("record", type(value), [self._put(v) for v in value])
        return ("value", value)

    def _get(self, where):
        if where[0] == "array":
            _, offset, dtype, shape = where
            size = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
            return np.frombuffer(os.pread(self._file.fileno(), size, offset), dtype=dtype).reshape(shape)
        if where[0] == "record":
            return where[1](*[self._get(w) for w in where[2]])
        return where[1]

    def __contains__(self, i) -> bool:
        return i in self._where

    def __setitem__(self, i, row: dict):
        self._where[i] = {k: self._put(v) for k, v in row.items()}

    def __getitem__(self, i) -> dict:
        return {k: self._get(w) for k, w in self._where[i].items()}


def scene_cache_root(args) -> Path | None:
    """``<--av2-dir or --data>/scene_cache`` when the command line asked for ``--scene-cache``, else None."""
    if not getattr(args, "scene_cache", False):
        return None
    return Path(getattr(args, "av2_dir", None) or args.data) / "scene_cache"
