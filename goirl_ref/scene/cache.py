"""Preprocessed scenes on disk, read back one batch at a time: the scene cache.

A split held in memory costs, per training scene, its raw ``Scenario`` (about 90 kB), its ``SceneInputs``
(about 320 kB) and, once stage 2 has drawn it, its stage-1 outputs (about 1.5 MB; the small config on the
2-m lattice), so a run's memory grows with the split. With the cache:

- ``ScenarioFiles``: the raw scenarios of a split as a sequence that reads a file when indexed; its
  ``fingerprint()`` hashes the files' bytes (and the reading code) one file at a time.
- ``prepare_cached``: preprocesses the split one scenario at a time into a cache folder (one file per kept
  scene) and returns a ``SceneCache``, a sequence (``len``, ``cache[i]`` -> SceneInputs read from disk,
  ``cache[a:b]`` / ``cache[int array]`` -> a SceneCache) that the training loops index like a list.
  The small arrays whole-split code reads (focal history and future, ids) stay in memory: ``summaries``.
- ``RowStore``: the stage-1 outputs of a cached split in an anonymous temporary file instead of a dict.

So only the current batch, the summaries and fixed-size parts (the validation scenes, the test memo)
are in memory, whatever the size of the training split. Numbers are the same bits as in memory: a
scene file holds every array as it was (dtype, shape, bytes), the rows come back as written.

Layout (``root``, e.g. ``<data>/scene_cache``)::

    <root>/<key>/scene_00000.bin ...   one SceneInputs each (``save_scene``)
    <root>/<key>/index.npz             written last: the kept rows, skip counts, each scene file's source
                                       and size, and the summary arrays

``key`` (16 hex digits, ``cache_key``) hashes the preprocessing config, ``t_f``, the data fingerprint,
the source of the preprocessing and cache code and the numpy / scipy versions: other data, another config
or other code gets another folder, and a folder with an index is reused as it is. Every file is written to
a temporary name and renamed into place, the index last, so a crash leaves no file that reads as valid.

What is checked: a folder without a readable index of its key is rebuilt (a crash, a damaged index); at
open every scene file's size is compared with the index and a missing or truncated one is rebuilt from its
source scenario (one line on stderr says which); at read a file's stamp (format, key, row, source) and the
CRC-32 of its arrays are checked, and a damaged file raises a one-line ValueError naming it.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import sys
import tempfile
import weakref
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import asdict, fields
from pathlib import Path
from typing import NamedTuple

import numpy as np
import scipy
from scipy import sparse

from goirl_ref.irl.grid import Grid
from goirl_ref.scene.preprocess import SceneInputs, prepare_scenes
from goirl_ref.scene.provenance import code_fingerprint, modules_behind

CACHE_FORMAT = "goirl-ref-scene-cache-v2"
MAGIC = b"GOIRLSC2"                    # first bytes of a scene file
ALIGN = 64                             # arrays start at multiples of 64 bytes in a scene file's blob
_READ_ERRORS = (ValueError, OSError, EOFError, KeyError, TypeError, zipfile.BadZipFile, zlib.error)


# ------------------------------------------------------------------------------------- one scene file

def _encode(name: str, value, arrays: dict) -> str:
    """Put one SceneInputs field into ``arrays`` (entries ``name`` or ``name.part``); returns its kind."""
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


def _decode(arrays: dict, name: str, kind: str):
    """The SceneInputs field ``name`` of kind ``kind`` back from ``arrays`` (``_encode``'s inverse)."""
    if kind == "str":
        return str(arrays[name])
    if kind == "grid":
        h, w, res, ox, oy = arrays[name]
        return Grid(int(h), int(w), float(res), (float(ox), float(oy)))
    if kind == "csr":
        return sparse.csr_matrix((arrays[f"{name}.data"], arrays[f"{name}.indices"], arrays[f"{name}.indptr"]),
                                 shape=tuple(int(n) for n in arrays[f"{name}.shape"]))
    if kind == "csr_tuple":
        return tuple(_decode(arrays, f"{name}.{k}", "csr") for k in range(int(arrays[f"{name}.n"])))
    if kind == "int_tuple":
        return tuple(int(v) for v in arrays[name])
    if kind == "int":
        return int(arrays[name])
    if kind == "float":
        return float(arrays[name])
    return arrays[name]


def _replace_atomic(path: Path, write) -> None:
    """``write(handle)`` into a temporary file beside ``path``, flushed to disk, then renamed onto ``path``
    (a reader sees the old file or the whole new one; a crash leaves only a hidden ``.tmp`` file)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def save_scene(scene: SceneInputs, path, stamp: dict) -> int:
    """Write one ``SceneInputs`` to ``path`` atomically; returns the file's size in bytes.

    File: ``MAGIC``, the header's length (8 bytes, little endian), a JSON header (``stamp``, e.g.
    {"key", "row", "source"}; each field's kind; each array's dtype, shape and offset; the CRC-32 of the
    blob) and the blob (every array's bytes at ``ALIGN``-byte offsets) compressed with zlib. One read and
    one decompression per scene (an ``.npz`` of the 90 arrays of a scene reads about 20 x slower)."""
    arrays, kinds = {}, {}
    for f in fields(SceneInputs):
        kinds[f.name] = _encode(f.name, getattr(scene, f.name), arrays)
    parts, table, offset = [], [], 0
    for name, value in arrays.items():
        data = np.ascontiguousarray(value).tobytes()
        pad = -offset % ALIGN
        parts += [b"\0" * pad, data]
        offset += pad
        table.append([name, value.dtype.str, list(value.shape), offset])
        offset += len(data)
    blob = b"".join(parts)
    header = json.dumps({"format": CACHE_FORMAT, **stamp, "kinds": kinds, "arrays": table,
                         "crc32": zlib.crc32(blob)}).encode()
    body = MAGIC + len(header).to_bytes(8, "little") + header + zlib.compress(blob, 1)
    _replace_atomic(Path(path), lambda handle: handle.write(body))
    return len(body)


def _damaged(path: Path, why: str) -> ValueError:
    return ValueError(f"{path}: damaged scene-cache file ({why}); remove {path.parent} to rebuild the cache")


def load_scene(path, stamp: dict) -> SceneInputs:
    """The ``SceneInputs`` of a ``save_scene`` file whose stamp is ``stamp``, field for field and bit for bit
    (dtypes, CSR index arrays, tuples; every array its own writeable copy). A file that is unreadable,
    truncated, of another stamp or whose CRC-32 does not match raises a one-line ValueError naming it."""
    path = Path(path)
    try:
        body = path.read_bytes()
        n = int.from_bytes(body[len(MAGIC):len(MAGIC) + 8], "little")
        header = json.loads(body[len(MAGIC) + 8:len(MAGIC) + 8 + n]) if body[:len(MAGIC)] == MAGIC else None
        blob = zlib.decompress(body[len(MAGIC) + 8 + n:]) if isinstance(header, dict) else None
    except _READ_ERRORS as err:
        raise _damaged(path, f"{type(err).__name__}: {' '.join(str(err).split())}") from None
    if blob is None:
        raise _damaged(path, "not a scene-cache file")
    found = {k: header.get(k) for k in ("format", *stamp)}
    if found != {"format": CACHE_FORMAT, **stamp}:
        raise _damaged(path, f"stamp {found}, expected {({'format': CACHE_FORMAT, **stamp})}")
    if zlib.crc32(blob) != header["crc32"]:
        raise _damaged(path, "CRC-32 mismatch")
    arrays = {name: np.frombuffer(blob, dtype=dtype, count=math.prod(shape), offset=offset).reshape(shape).copy()
              for name, dtype, shape, offset in header["arrays"]}
    return SceneInputs(**{f.name: _decode(arrays, f.name, header["kinds"][f.name]) for f in fields(SceneInputs)})


# ------------------------------------------------------------------------------- raw scenarios, lazily

class ScenarioFiles(Sequence):
    """The raw ``Scenario``s of a split, read from their files when indexed: ``len``, ``files[i]`` ->
    ``reader(paths[i])`` (read every time), ``files[slice]`` / ``files[int array]`` -> a ScenarioFiles.

    ``paths``: one file (``.npz``) or folder (an Argoverse 2 scenario) per scenario; ``reader``: the function
    that reads one (``scene.npz.load_scenario_npz``, ``scene.av2.load_scenario``)."""

    def __init__(self, paths, reader):
        self.paths, self.reader = [Path(p) for p in paths], reader

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, i):
        if isinstance(i, slice) or (isinstance(i, (list, np.ndarray)) and np.ndim(i) == 1):
            return ScenarioFiles([self.paths[int(r)] for r in np.arange(len(self))[i]], self.reader)
        return self.reader(self.paths[i])          # IndexError past the end ends iteration

    def fingerprint(self) -> str:
        """16 hex digits of sha256 over every file's name and bytes (an Argoverse 2 folder: each file in it,
        in name order) and the source of the reading code, one file in memory at a time."""
        digest = hashlib.sha256(code_fingerprint(modules_behind(sys.modules[self.reader.__module__])).encode())
        for path in self.paths:
            for item in sorted(p for p in path.iterdir() if p.is_file()) if path.is_dir() else [path]:
                digest.update(f"{path.name}/{item.name}\0".encode())
                with open(item, "rb") as handle:
                    for chunk in iter(lambda: handle.read(1 << 20), b""):
                        digest.update(chunk)
        digest.update(f"n={len(self.paths)}".encode())
        return digest.hexdigest()[:16]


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

    ``folder``: the cache folder; ``key``: its ``cache_key``; ``rows``: the folder's scene numbers of these
    scenes (N,); ``sources``: each one's source file name (N,); ``summary``: {name: (N, ...)} arrays of
    ``SUMMARY_FIELDS`` and ``scenario_id``, kept in memory."""

    def __init__(self, folder, key: str, rows, sources, summary: dict):
        self.folder, self.key, self.rows, self.sources = Path(folder), key, np.asarray(rows), np.asarray(sources)
        self.summary = summary

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i):
        if isinstance(i, slice) or (isinstance(i, (list, np.ndarray)) and np.ndim(i) == 1):
            pick = np.arange(len(self))[i]
            return SceneCache(self.folder, self.key, self.rows[pick], self.sources[pick],
                              {k: v[pick] for k, v in self.summary.items()})
        row = int(self.rows[i])                         # IndexError past the end ends iteration
        return load_scene(_scene_file(self.folder, row), _stamp(self.key, row, self.sources[i]))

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

def cache_key(fingerprint: str, preprocess_config, t_f: int) -> str:
    """16 hex digits of sha256 over the cache format, the data ``fingerprint`` (``ScenarioFiles.fingerprint``),
    ``preprocess_config``, ``t_f``, the source of the preprocessing and cache code and the numpy / scipy
    versions (preprocessing with another version may differ in the last bit from what is on disk)."""
    code = code_fingerprint(modules_behind(sys.modules[__name__]))
    record = {"format": CACHE_FORMAT, "data": fingerprint, "preprocess": asdict(preprocess_config), "t_f": t_f,
              "code": code, "numpy": np.__version__, "scipy": scipy.__version__, "python": platform.python_version()}
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()[:16]


def _scene_file(folder: Path, row: int) -> Path:
    return folder / f"scene_{row:05d}.bin"


def _stamp(key: str, row: int, source) -> dict:
    return {"key": key, "row": int(row), "source": str(source)}


def _source_name(scenarios, i: int, scenario) -> str:
    """What a scene file says it came from: the raw file's name for ``ScenarioFiles``, else the id."""
    return scenarios.paths[i].name if isinstance(scenarios, ScenarioFiles) else str(scenario.scenario_id)


def _read_index(folder: Path, key: str):
    """(summary, kept, skipped, sources, sizes) of ``folder/index.npz``, or None when it is missing,
    unreadable or of another key (the folder is then rebuilt)."""
    path = folder / "index.npz"
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            if (str(data["format"]), str(data["key"])) != (CACHE_FORMAT, key):
                raise ValueError(f"format {data['format']} and key {data['key']}, expected {CACHE_FORMAT} and {key}")
            summary = {k: data[k] for k in ("scenario_id", *SUMMARY_FIELDS)}
            kept, sizes, sources = data["kept"], data["sizes"], data["sources"]
            skipped = json.loads(str(data["skipped"]))
        if any(len(v) != len(kept) for v in (*summary.values(), sizes, sources)):
            raise ValueError("arrays of different lengths")
    except _READ_ERRORS as err:
        print(f"scene cache: {path} unreadable ({type(err).__name__}: {' '.join(str(err).split())}); "
              f"rebuilding {folder}", file=sys.stderr)
        return None
    return summary, kept, skipped, sources, sizes


def _stack(name: str, values: list, folder: Path) -> np.ndarray:
    if len({np.shape(v) for v in values}) > 1:
        raise ValueError(f"prepare_cached: {name} differs in shape between scenes "
                         f"({sorted({np.shape(v) for v in values})}); {folder} caches one shape per split")
    return np.stack(values)


def _writable(folder: Path) -> None:
    """Make ``folder`` (and its parents), or raise a one-line ValueError saying how to do without it."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"cannot write the scene cache in {folder} ({err.strerror or err}): pass "
                         f"--scene-cache-dir DIR (a writable folder) or --no-scene-cache") from None


def _build(scenarios, folder: Path, key: str, preprocess_config, t_f: int):
    """Preprocess ``scenarios`` one at a time into ``folder``; the index last. Returns what ``_read_index`` does."""
    _writable(folder)
    kept, skipped, sources, sizes = [], {}, [], []
    small = {k: [] for k in ("scenario_id", *SUMMARY_FIELDS)}
    for i, scenario in enumerate(scenarios):
        scenes, _, why = prepare_scenes([scenario], preprocess_config, t_f)
        for reason, count in why.items():
            skipped[reason] = skipped.get(reason, 0) + count
        if not scenes:
            continue
        scene, row, source = scenes[0], len(kept), _source_name(scenarios, i, scenario)
        sizes.append(save_scene(scene, _scene_file(folder, row), _stamp(key, row, source)))
        kept.append(i)
        sources.append(source)
        for name, value in zip(small, (scene.scenario_id, scene.agent_history[0], scene.agent_history_valid[0],
                                       scene.focal_future[:t_f], scene.focal_future_valid[:t_f])):
            small[name].append(np.array(value))     # a copy: a view would keep the scene's whole array alive
    summary = {name: _stack(name, values, folder) if values else np.zeros(0) for name, values in small.items()}
    summary["scenario_id"] = np.array(small["scenario_id"], dtype=np.str_)
    index = {**summary, "format": np.array(CACHE_FORMAT), "key": np.array(key), "kept": np.array(kept, np.int64),
             "sources": np.array(sources, dtype=np.str_), "sizes": np.array(sizes, np.int64),
             "skipped": np.array(json.dumps(skipped))}
    _replace_atomic(folder / "index.npz", lambda handle: np.savez(handle, **index))
    return summary, np.array(kept, np.int64), skipped, np.array(sources, dtype=np.str_), np.array(sizes, np.int64)


def _repair(scenarios, folder: Path, key: str, kept, sources, sizes, preprocess_config, t_f: int) -> None:
    """Rewrite every scene file that is missing or not of its indexed size from its source scenario."""
    bad = [row for row, size in enumerate(sizes) if not _scene_file(folder, row).exists()
           or _scene_file(folder, row).stat().st_size != size]
    for row in bad:
        scenes, _, _ = prepare_scenes([scenarios[int(kept[row])]], preprocess_config, t_f)
        if not scenes or save_scene(scenes[0], _scene_file(folder, row), _stamp(key, row, sources[row])) != sizes[row]:
            raise ValueError(f"{_scene_file(folder, row)}: rebuilding it gave another scene than the index "
                             f"describes; remove {folder} to rebuild the cache")
    if bad:
        print(f"scene cache: rebuilt {len(bad)} missing or truncated scene file(s) in {folder}", file=sys.stderr)


def prepare_cached(scenarios, fingerprint: str, preprocess_config, t_f: int, root):
    """``scene.preprocess.prepare_scenes`` through the cache in ``root``: (SceneCache, kept rows, skipped).

    ``scenarios``: a sequence of ``Scenario`` (a ``ScenarioFiles`` or a list), read one at a time;
    ``fingerprint``: what identifies them (``ScenarioFiles.fingerprint()``); ``kept rows``: the indices
    into ``scenarios`` of the kept scenes (``scenarios[rows]`` are the kept scenarios); ``skipped``:
    reason -> count. A folder of the same key is read instead of preprocessing (scene
    files missing or truncated are rebuilt from their scenarios)."""
    key = cache_key(fingerprint, preprocess_config, t_f)
    folder = Path(root) / key
    found = _read_index(folder, key)
    if found is None:
        found = _build(scenarios, folder, key, preprocess_config, t_f)
    else:
        _repair(scenarios, folder, key, found[1], found[3], found[4], preprocess_config, t_f)
    summary, kept, skipped, sources, _ = found
    return SceneCache(folder, key, np.arange(len(kept)), sources, summary), kept, skipped


# ------------------------------------------------------------------------------- stage-1 rows on disk

class RowStore:
    """A dict-like ``{scene index: {name: row}}`` whose arrays live in an anonymous temporary file.

    ``store[i] = row`` appends every ndarray of ``row`` to the file and keeps only (offset, dtype, shape)
    in memory; ``store[i]`` reads them back (``os.pread``: bit for bit, read-only arrays). Scalars stay
    in memory. The file has no name (``tempfile.TemporaryFile``), so it disappears with the process, crash
    or not; a forked child can read it, but only the process that made the store writes to it (two
    writers would share the offsets).
    ``folder``: where the file's disk space comes from (None: the system temp folder)."""

    def __init__(self, folder=None):
        if folder is not None:
            _writable(Path(folder))
        self.folder = folder
        self._file = tempfile.TemporaryFile(prefix="stage1-rows-", dir=folder)
        self._end, self._where, self._pid = 0, {}, os.getpid()
        weakref.finalize(self, self._file.close)         # closed (and its disk space freed) with the store

    def _put(self, value):
        if isinstance(value, np.ndarray):
            data = np.ascontiguousarray(value).tobytes()
            try:
                if os.pwrite(self._file.fileno(), data, self._end) != len(data):
                    raise OSError("short write")
            except OSError as err:                 # e.g. the disk is full: the run resumes from its checkpoint
                raise ValueError(f"RowStore: cannot write stage-1 rows in {self.folder or tempfile.gettempdir()} "
                                 f"({err.strerror or err}); free disk space, or pass --scene-cache-dir DIR or "
                                 f"--no-scene-cache") from None
            self._end += len(data)
            return ("array", self._end - len(data), value.dtype.str, value.shape)
        return ("value", value)

    def _get(self, where):
        if where[0] == "array":
            _, offset, dtype, shape = where
            size = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
            return np.frombuffer(os.pread(self._file.fileno(), size, offset), dtype=dtype).reshape(shape)
        return where[1]

    def __contains__(self, i) -> bool:
        return i in self._where

    def __len__(self) -> int:
        return len(self._where)

    def __setitem__(self, i, row: dict):
        if os.getpid() != self._pid:
            raise ValueError(f"RowStore: written from process {os.getpid()}, made by {self._pid} (one writer)")
        self._where[i] = {k: self._put(v) for k, v in row.items()}

    def __getitem__(self, i) -> dict:
        return {k: self._get(w) for k, w in self._where[i].items()}
