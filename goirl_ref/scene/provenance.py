"""What made a generated dataset, and whether today's code would make the same: stale data is refused.

``generate_dataset`` records in ``<data>/manifest.json``, besides its generator ``settings``:

    package_version       goirl_ref.__version__ at generation time
    code_fingerprint      sha256 (first 16 hex digits) of the source text of every module that makes
                          scenes: the dataset module and, transitively, each ``goirl_ref`` module its
                          globals come from (synthetic layouts, traffic, recording, scenario), found by
                          importing them, so the list follows the code wherever it lives; line endings
                          are normalised to ``\\n`` before hashing
    versions              python / numpy / scipy (for the record; not compared)
    content_fingerprints  {split: sha256 of the split's scenes}, see ``content_fingerprint``
    stale                 what differed when a folder was resumed with ``--allow-stale`` (absent if never)

``refuse_other_dataset`` (``generate`` on an existing folder) and ``check_data`` (``train`` / ``run`` /
``evaluate``) compare a folder's manifest with the current settings and code and raise
``StaleDataError`` (a ValueError) naming what differs, unless ``allow_stale`` is set. A folder without a
manifest (real Argoverse 2 data, a hand-made folder) is not checked.
"""
from __future__ import annotations

import hashlib
import importlib
import json
import platform
import sys
from pathlib import Path
from types import ModuleType

import numpy as np

# where generate_dataset lives (first one that imports); everything else is found from its imports
DATASET_MODULE = "goirl_ref.scene.synthetic.dataset"     # imported lazily: it imports this module
ROUND_DECIMALS = 6             # content fingerprints see positions etc. to 1e-6 (1 micrometre)


class StaleDataError(ValueError):
    """A data folder made with other settings or other generator code than the current ones."""


# ------------------------------------------------------------------------------- code fingerprint

def _dataset_module() -> ModuleType:
    return importlib.import_module(DATASET_MODULE)


def _project_module(value):
    """The ``goirl_ref`` module ``value`` is (a module) or comes from (a function, class, instance)."""
    try:
        name = value.__name__ if isinstance(value, ModuleType) else getattr(value, "__module__", None)
    except Exception:                 # noqa: BLE001 - an exotic global; it is not project code
        return None
    if isinstance(name, str) and (name == "goirl_ref" or name.startswith("goirl_ref.")):
        return sys.modules.get(name)
    return None


def generator_modules() -> list:
    """The modules whose source makes scenes: the dataset module and the ``goirl_ref`` modules its
    globals come from, transitively (this module excluded: it only describes data). Sorted by name."""
    return modules_behind(_dataset_module())


def modules_behind(root: ModuleType) -> list:
    """``root`` and the ``goirl_ref`` modules its globals come from, transitively (this module excluded),
    sorted by name: the code whose source decides what ``root`` computes."""
    found, todo = {}, [root]
    while todo:
        module = todo.pop()
        if module.__name__ in found or module.__name__ == __name__:
            continue
        found[module.__name__] = module
        for value in vars(module).values():
            other = _project_module(value)
            if other is not None and other.__name__ not in found:
                todo.append(other)
    return [found[name] for name in sorted(found)]


def code_fingerprint(modules=None) -> str:
    """sha256 (16 hex digits) over (module name, source text with ``\\n`` line endings) of
    ``modules`` (default ``generator_modules()``), in name order."""
    digest = hashlib.sha256()
    for module in sorted(modules if modules is not None else generator_modules(), key=lambda m: m.__name__):
        path = getattr(module, "__file__", None)
        if not path:
            raise ValueError(f"code_fingerprint: module {module.__name__} has no source file")
        text = Path(path).read_bytes().replace(b"\r\n", b"\n").replace(b"\r", b"\n")
        digest.update(module.__name__.encode() + b"\0" + text + b"\0")
    return digest.hexdigest()[:16]


def made_by() -> dict:
    """The manifest fields saying what makes data now (besides the package version): the generator
    code fingerprint and the versions of python / numpy / scipy."""
    import scipy
    return dict(code_fingerprint=code_fingerprint(),
                versions=dict(python=platform.python_version(), numpy=np.__version__, scipy=scipy.__version__))


# ---------------------------------------------------------------------------- content fingerprint

def _feed(digest, name: str, value) -> None:
    """Hash one field: its name, kind and shape, then its bytes (floats rounded, -0.0 made 0.0)."""
    if isinstance(value, str):
        data, kind, shape = value.encode(), "s", ()
    elif isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
        data, kind, shape = "\x1f".join(value).encode(), "s", (len(value),)
    else:
        array = np.asarray(value)
        if array.dtype.kind == "f":
            data = (np.round(array.astype(np.float64), ROUND_DECIMALS) + 0.0).tobytes()
        elif array.dtype.kind in "biu":
            data = np.ascontiguousarray(array, dtype=np.int64).tobytes()
        else:
            raise ValueError(f"content_fingerprint: field {name} has unsupported dtype {array.dtype}")
        kind, shape = array.dtype.kind, array.shape
    digest.update(f"{name}:{kind}:{shape}:".encode() + data + b"\0")


def _scene_fields(s):
    """(name, value) of every field of a Scenario, map included, in a fixed order."""
    yield from (("scenario_id", s.scenario_id), ("city", s.city), ("positions", s.positions),
                ("valid", s.valid), ("headings", s.headings), ("velocities", s.velocities),
                ("timestamps", s.timestamps), ("track_ids", list(s.track_ids)),
                ("object_types", list(s.object_types)), ("track_categories", s.track_categories),
                ("focal_index", s.focal_index), ("n_observed", s.n_observed),
                ("av_index", -1 if s.av_index is None else s.av_index))
    for lane in s.map.lanes.values():
        yield from (("lane.id", lane.id), ("lane.centerline", lane.centerline),
                    ("lane.left_boundary", lane.left_boundary), ("lane.right_boundary", lane.right_boundary),
                    ("lane.predecessors", np.asarray(lane.predecessors, np.int64)),
                    ("lane.successors", np.asarray(lane.successors, np.int64)),
                    ("lane.left_neighbor", -1 if lane.left_neighbor is None else lane.left_neighbor),
                    ("lane.right_neighbor", -1 if lane.right_neighbor is None else lane.right_neighbor),
                    ("lane.is_intersection", bool(lane.is_intersection)), ("lane.type", lane.lane_type))
    for polygon in s.map.drivable_areas:
        yield "drivable_area", polygon
    for polygon in s.blocked_regions:
        yield "blocked_region", polygon


def content_fingerprint(scenarios) -> str:
    """sha256 (16 hex digits) of a sequence of ``Scenario``: every array rounded to 1e-6
    (``np.round(x, 6) + 0.0`` as float64 bytes), ints / bools as int64, strings as UTF-8, in the
    scenes' order. Rounding makes it blind to last-bit differences between CPUs (the SIMD paths
    numpy picks); a change of 1e-3 anywhere changes it."""
    digest = hashlib.sha256()
    n = 0
    for scenario in scenarios:
        digest.update(b"scene\0")
        for name, value in _scene_fields(scenario):
            _feed(digest, name, value)
        n += 1
    digest.update(f"n={n}".encode())
    return digest.hexdigest()[:16]


def split_fingerprints(out_dir, counts: dict) -> dict:
    """``{split: content_fingerprint}`` of the scene files of each non-empty split folder (all the
    ``scene_*.npz`` files, in name order: what training reads)."""
    load_split = _dataset_module().load_generated_split
    return {split: content_fingerprint(load_split(Path(out_dir) / split)) for split, n in counts.items() if n}


# ------------------------------------------------------------------------------------ the checks

def read_manifest(path) -> dict:
    path = Path(path)
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable dataset manifest ({exc})") from exc
    if not isinstance(manifest, dict):
        raise ValueError(f"{path}: a dataset manifest must be a JSON object, got {type(manifest).__name__}")
    return manifest


def _short(value, width=60) -> str:
    text = json.dumps(value, sort_keys=True)
    return text if len(text) <= width else text[:width - 3] + "..."


def differences(manifest: dict, settings: dict | None = None, fingerprint: str | None = None) -> list:
    """What in ``manifest`` differs from the current ``settings`` (None: not compared) and generator
    code ``fingerprint`` (None: today's), as readable strings; also a past ``--allow-stale`` resume
    and an unfinished generation. Empty: the folder is what the code makes now."""
    found = []
    if settings is not None and manifest.get("settings") != settings:
        old = manifest.get("settings") or {}
        keys = [k for k in dict.fromkeys([*old, *settings]) if old.get(k) != settings.get(k)]
        found.append("other settings (" + "; ".join(f"{k}: {_short(old.get(k))} there, {_short(settings.get(k))} now"
                                                  for k in keys) + ")")
    fingerprint = code_fingerprint() if fingerprint is None else fingerprint
    if manifest.get("code_fingerprint") != fingerprint:
        old = manifest.get("code_fingerprint") or "not recorded (older goirl-ref)"
        found.append(f"other generator code (fingerprint {old} there, {fingerprint} now; made by goirl-ref "
                     f"{manifest.get('package_version', '?')})")
    if manifest.get("stale"):
        found.append("resumed with --allow-stale from data made differently: " + "; ".join(manifest["stale"]))
    return found


def refuse_other_dataset(manifest_path, settings: dict, allow_stale: bool = False) -> list:
    """``generate``'s check of an existing folder: returns the differences (empty: resume safely);
    raises StaleDataError when there are any and ``allow_stale`` is not set."""
    manifest_path = Path(manifest_path)
    if not manifest_path.exists():
        return []
    found = differences(read_manifest(manifest_path), settings)
    if found and not allow_stale:
        raise StaleDataError(f"{manifest_path}: the folder holds a dataset made differently: {'; '.join(found)}. "
                             "Regenerate into an empty folder (or delete this one), or pass --allow-stale to "
                             "resume into it knowingly (mixed data)")
    return found


def check_data(data_dir, av2_dir=None, allow_stale: bool = False) -> list:
    """``train`` / ``run`` / ``evaluate``: refuse a ``data_dir`` (``--data``) whose manifest does not match
    the current generator code (or was resumed with --allow-stale, or never finished) unless
    ``allow_stale``; then only warn. Returns the differences found. Real data (``av2_dir`` given) and
    folders without a manifest pass."""
    if av2_dir is not None or data_dir is None or not (Path(data_dir) / "manifest.json").exists():
        return []
    path = Path(data_dir) / "manifest.json"
    manifest = read_manifest(path)
    found = differences(manifest)
    if not manifest.get("complete", False):
        found.append("generation did not finish (complete: false); rerun the same generate command")
    if found and not allow_stale:
        raise StaleDataError(f"{path}: this data was made differently from what the code makes now: "
                             f"{'; '.join(found)}. Regenerate it (python -m goirl_ref generate --out <empty "
                             "folder>), or pass --allow-stale to use it knowingly")
    for line in found:
        print(f"warning: {data_dir}: {line} (--allow-stale)", file=sys.stderr)
    return found


def describe(manifest: dict) -> str:
    """Lines for ``generate`` to print: code and content fingerprints."""
    lines = [f"generator code fingerprint {manifest.get('code_fingerprint')} (goirl-ref "
             f"{manifest.get('package_version')})"]
    lines += [f"content fingerprint {split}: {fp}" for split, fp in manifest.get("content_fingerprints", {}).items()]
    lines += [f"warning: resumed with --allow-stale: {line}" for line in manifest.get("stale", [])]
    return "\n".join(lines)
