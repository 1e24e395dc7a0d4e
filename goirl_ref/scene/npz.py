""".npz storage of a ``Scenario``: one pickle-free file per scene, exact round trip.

Ragged polylines (lane centerlines and boundaries, drivable areas, blocked regions) are stored as
concatenated points + offsets, lane id lists the same way, ``None`` ids as -1. ``load_scenario_npz``
checks every field (kind, dimensions, offsets) and names the file and field in its ``ValueError``.
"""
from __future__ import annotations

import zipfile
import zlib
from pathlib import Path

import numpy as np

from goirl_ref.scene.scenario import LaneSegment, MapData, Scenario, validate_scenario

NPZ_FORMAT = "goirl-ref-scenario-v1"


def _pack_points(polylines: list) -> tuple:
    """List of (P_i, 2) arrays -> (sum P_i, 2) points and (M + 1,) offsets."""
    offsets = np.concatenate([[0], np.cumsum([len(p) for p in polylines], dtype=np.int64)]).astype(np.int64)
    points = np.concatenate(polylines, axis=0) if polylines else np.zeros((0, 2), dtype=np.float64)
    return points, offsets


def _pack_ids(id_lists: list) -> tuple:
    """List of int lists -> flat (sum len_i,) ids and (M + 1,) offsets."""
    flat = np.array([i for ids in id_lists for i in ids], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum([len(ids) for ids in id_lists], dtype=np.int64)]).astype(np.int64)
    return flat, offsets


def save_scenario_npz(scenario: Scenario, path) -> Path:
    """Write ``scenario`` to one ``.npz`` file (no pickle; exact round trip with ``load_scenario_npz``).

    Layout: the agent arrays as they are; strings as fixed-width unicode arrays; ``av_index`` and lane
    neighbours ``None`` as -1; each ragged list (lane polylines, predecessor / successor lists,
    drivable areas, blocked regions) as ``<name>_points`` (or ``<name>``) concatenated along axis 0 plus
    ``<name>_offsets`` (M + 1,) so that item i is ``points[offsets[i]:offsets[i + 1]]``.
    Returns the path written (exactly ``path``: no ``.npz`` suffix is appended).
    """
    validate_scenario(scenario)
    lanes = list(scenario.map.lanes.values())
    arrays = dict(
        format=np.array(NPZ_FORMAT),
        scenario_id=np.array(scenario.scenario_id), city=np.array(scenario.city),
        positions=scenario.positions, valid=scenario.valid, headings=scenario.headings,
        velocities=scenario.velocities, timestamps=scenario.timestamps,
        track_ids=np.array(scenario.track_ids, dtype=np.str_),
        object_types=np.array(scenario.object_types, dtype=np.str_),
        track_categories=scenario.track_categories.astype(np.int64),
        focal_index=np.array(scenario.focal_index, dtype=np.int64),
        n_observed=np.array(scenario.n_observed, dtype=np.int64),
        av_index=np.array(-1 if scenario.av_index is None else scenario.av_index, dtype=np.int64),
        lane_ids=np.array([lane.id for lane in lanes], dtype=np.int64),
        lane_left_neighbor=np.array([-1 if l.left_neighbor is None else l.left_neighbor for l in lanes], np.int64),
        lane_right_neighbor=np.array([-1 if l.right_neighbor is None else l.right_neighbor for l in lanes], np.int64),
        lane_is_intersection=np.array([bool(lane.is_intersection) for lane in lanes], dtype=np.bool_),
        lane_type=np.array([lane.lane_type for lane in lanes], dtype=np.str_),
    )
    for name in ("centerline", "left_boundary", "right_boundary"):
        arrays[f"lane_{name}_points"], arrays[f"lane_{name}_offsets"] = _pack_points([getattr(l, name) for l in lanes])
    for name in ("predecessors", "successors"):
        arrays[f"lane_{name}"], arrays[f"lane_{name}_offsets"] = _pack_ids([getattr(l, name) for l in lanes])
    arrays["drivable_area_points"], arrays["drivable_area_offsets"] = _pack_points(scenario.map.drivable_areas)
    arrays["blocked_region_points"], arrays["blocked_region_offsets"] = _pack_points(scenario.blocked_regions)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as handle:
        np.savez_compressed(handle, **arrays)
    return path


_KINDS = {"f": "float", "b": "bool", "iu": "int", "U": "str"}


def _npz_field(data, path: Path, name: str, kinds: str, ndim: int) -> np.ndarray:
    """Read one member, checking it exists and has the expected dtype kind and number of dimensions."""
    if name not in data.files:
        raise ValueError(f"{path}: missing field '{name}'")
    try:
        value = data[name]
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as err:
        raise ValueError(f"{path}: field '{name}' cannot be read ({err})") from None
    if value.dtype.kind not in kinds or value.ndim != ndim:
        raise ValueError(f"{path}: field '{name}' must be a {ndim}-d {_KINDS[kinds]} array, "
                         f"got dtype {value.dtype} with shape {value.shape}")
    return value


def _unpack(path: Path, name: str, items: np.ndarray, offsets: np.ndarray, count: int) -> list:
    """Inverse of ``_pack_points`` / ``_pack_ids``, checking the offsets."""
    if (offsets.shape != (count + 1,) or offsets[0] != 0 or np.any(np.diff(offsets) < 0)
            or offsets[-1] != len(items)):
        raise ValueError(f"{path}: field '{name}_offsets' must be {count + 1} non-decreasing offsets from 0 "
                         f"to {len(items)}, got {offsets.tolist()}")
    return [items[a:b].copy() for a, b in zip(offsets[:-1], offsets[1:])]


def load_scenario_npz(path) -> Scenario:
    """Read a Scenario written by ``save_scenario_npz`` (``allow_pickle=False``) and validate it.

    A missing, truncated or corrupt file, a missing field, a field of the wrong dtype / rank, or
    inconsistent offsets raise ValueError naming the file and the field.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: file not found")
    try:
        data = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise ValueError(f"{path}: not a readable .npz archive ({err})") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: expected an .npz archive of named fields, found a single .npy array")
    with data:
        field_ = lambda name, kinds, ndim: _npz_field(data, path, name, kinds, ndim)  # noqa: E731
        if str(field_("format", "U", 0)) != NPZ_FORMAT:
            raise ValueError(f"{path}: field 'format' must be {NPZ_FORMAT!r}")
        lane_ids = field_("lane_ids", "iu", 1)
        n_lanes = len(lane_ids)
        polylines = {name: _unpack(path, f"lane_{name}", field_(f"lane_{name}_points", "f", 2).astype(np.float64),
                                   field_(f"lane_{name}_offsets", "iu", 1), n_lanes)
                     for name in ("centerline", "left_boundary", "right_boundary")}
        id_lists = {name: _unpack(path, f"lane_{name}", field_(f"lane_{name}", "iu", 1),
                                  field_(f"lane_{name}_offsets", "iu", 1), n_lanes)
                    for name in ("predecessors", "successors")}
        per_lane = {name: field_(name, kinds, 1) for name, kinds in (
            ("lane_left_neighbor", "iu"), ("lane_right_neighbor", "iu"), ("lane_is_intersection", "b"),
            ("lane_type", "U"))}
        for name, value in per_lane.items():
            if len(value) != n_lanes:
                raise ValueError(f"{path}: field '{name}' must have {n_lanes} entries, got {len(value)}")
        lanes = {}
        for i, lane_id in enumerate(lane_ids.tolist()):
            left, right = int(per_lane["lane_left_neighbor"][i]), int(per_lane["lane_right_neighbor"][i])
            lanes[lane_id] = LaneSegment(
                id=lane_id, centerline=polylines["centerline"][i], left_boundary=polylines["left_boundary"][i],
                right_boundary=polylines["right_boundary"][i],
                predecessors=id_lists["predecessors"][i].tolist(), successors=id_lists["successors"][i].tolist(),
                left_neighbor=None if left < 0 else left, right_neighbor=None if right < 0 else right,
                is_intersection=bool(per_lane["lane_is_intersection"][i]), lane_type=str(per_lane["lane_type"][i]))
        offsets_da = field_("drivable_area_offsets", "iu", 1)
        drivable = _unpack(path, "drivable_area", field_("drivable_area_points", "f", 2).astype(np.float64),
                           offsets_da, len(offsets_da) - 1)
        offsets_br = field_("blocked_region_offsets", "iu", 1)
        blocked = _unpack(path, "blocked_region", field_("blocked_region_points", "f", 2).astype(np.float64),
                          offsets_br, len(offsets_br) - 1)
        av_index = int(field_("av_index", "iu", 0))
        scenario = Scenario(
            scenario_id=str(field_("scenario_id", "U", 0)),
            positions=field_("positions", "f", 3), valid=field_("valid", "b", 2),
            headings=field_("headings", "f", 2), velocities=field_("velocities", "f", 3),
            track_ids=[str(v) for v in field_("track_ids", "U", 1)],
            object_types=[str(v) for v in field_("object_types", "U", 1)],
            track_categories=field_("track_categories", "iu", 1),
            focal_index=int(field_("focal_index", "iu", 0)), n_observed=int(field_("n_observed", "iu", 0)),
            timestamps=field_("timestamps", "f", 1), map=MapData(lanes=lanes, drivable_areas=drivable),
            av_index=None if av_index < 0 else av_index, city=str(field_("city", "U", 0)),
            blocked_regions=blocked)
    try:
        return validate_scenario(scenario)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def load_generated_split(split_dir):
    """Iterate the ``Scenario``s stored in one split folder (``<out>/<split>/scene_*.npz``) in file-name order,
    each file validated on load. (``experiments.load_split`` instead picks the split's source: a dataset
    folder or Argoverse 2 scenario folders, and returns a list.)"""
    split_dir = Path(split_dir)
    if not split_dir.is_dir():
        raise ValueError(f"load_generated_split: {split_dir} is not a folder of scene_*.npz files")
    for path in sorted(split_dir.glob("scene_*.npz")):
        yield load_scenario_npz(path)
