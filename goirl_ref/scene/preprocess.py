"""Scene preprocessing: a ``Scenario`` -> the arrays the encoders and the MaxEnt core read (Sec. 3.3, App. A.1).

Everything is in the **agent-centric frame** (Sec. 4.1): origin at the focal agent's last observed
position, +x along its heading; ``SceneInputs.to_world_frame`` maps predictions back. Out come
(App. A.1): the agents' kinematic histories ``A in R^{N_a x t_p x F'_a}``; the lane graph
``V_l in R^{N_l x 2}`` of midpoints of centerlines resampled every ~2 m with their displacements
(App. A.1 ``u_i = psi_1(dv_i) + psi_2(v_i)``) and the adjacencies of the dilated LaneConv
``Upsilon_pre^sigma, Upsilon_suc^sigma`` (sigma in {1,2,4,8,16,32}), ``Upsilon_left, Upsilon_right``
(App. A.1 ``C_L``) as ``scipy.sparse`` CSR; the drivable-area lattice ``V_d in R^{N_d x 2}`` (1 m, minus the
barricades) with 8-neighbour dilated edges; the fine grid (100 x 100 at 1 m) with the feature
adaptor's nearest-DA-node index per cell; the coarse MDP grid (25 x 25) with the focal's quantized
future as the demonstration (Sec. 3.4). Choices where the paper is silent are written in
``PreprocessConfig`` and ``SceneInputs``. Timing per stage: ``scene/timing.py``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from matplotlib.path import Path
from scipy import sparse
from scipy.spatial import cKDTree

from goirl_ref.irl.grid import Grid
from goirl_ref.irl.quantize import pad_plans, quantize_trajectory
from goirl_ref.scene.geometry import resample_polylines_by_spacing
from goirl_ref.scene.scenario import Scenario, validate_scenario

# (d_row, d_col) of the 8 lattice neighbours; each offset and its negation are both present, so the
# DA edge list holds every edge in both directions.
EIGHT_NEIGHBOURS = np.array([[-1, -1], [-1, 0], [-1, 1], [0, -1], [0, 1], [1, -1], [1, 0], [1, 1]])


@dataclass(frozen=True)
class PreprocessConfig:
    """All sizes of the preprocessing (metres unless said otherwise)."""
    agent_radius: float = 80.0             # agents farther than this from the focal at present are dropped
    lane_radius: float = 80.0              # lane nodes farther than this from the origin are dropped
    lane_spacing: float = 2.0              # centerlines resampled with steps of at most this length
    lane_dilations: tuple = (1, 2, 4, 8, 16, 32)   # sigma of the LaneConv C_L (App. A.1)
    lateral_max_distance: float = 4.0      # left/right: nearest node of the neighbour lane within this
    da_resolution: float = 1.0             # DA lattice spacing (App. A.1: 1 m)
    da_dilations: tuple = (1, 2, 4, 8)     # DA 8-neighbour edges at these lattice offsets
    grid_size: int = 100                   # fine grid cells per side (Sec. 4.1: 100 x 100)
    grid_resolution: float = 1.0           # fine grid cell side
    grid_center: tuple = (0.0, 0.0)        # fine grid centre in the agent frame (paper: the agent)
    coarse_factor: int = 4                 # 100 -> 25 (Sec. 4.1)
    horizon: int = 25                      # MDP horizon H (Sec. 4.1)
    adaptor_max_distance: float = 1.0      # App. A.1: cells farther than 1 m from every DA node get zeros
    heading_lookback: int = 5              # heading from the displacement over this many history steps
    min_heading_displacement: float = 0.5  # below it (slow / parked) use the recorded heading

    def __post_init__(self):
        for name in ("agent_radius", "lane_radius", "lane_spacing", "lateral_max_distance",
                     "da_resolution", "grid_resolution", "adaptor_max_distance"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"PreprocessConfig.{name} must be a positive number, got {value}")
        for name in ("lane_dilations", "da_dilations"):
            dil = tuple(getattr(self, name))
            if not dil or any(int(d) != d or d < 1 for d in dil):
                raise ValueError(f"PreprocessConfig.{name} must be positive ints, got {dil}")
            object.__setattr__(self, name, tuple(int(d) for d in dil))
        for name in ("grid_size", "coarse_factor", "horizon", "heading_lookback"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"PreprocessConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.grid_size % self.coarse_factor:
            raise ValueError(f"PreprocessConfig: grid_size {self.grid_size} is not divisible by "
                             f"coarse_factor {self.coarse_factor}")


@dataclass(frozen=True)
class SceneInputs:
    """One preprocessed scene; every coordinate is in the agent frame (metres).

    Frame: ``origin`` (2,) world position of the focal at present; ``rotation`` (2, 2) with
    ``agent = (world - origin) @ rotation.T`` and ``world = agent @ rotation + origin``; ``heading``
    the focal's heading (rad, world frame) that became +x.

    Agents (N_a agents, T_obs = ``scenario.n_observed`` history steps, row 0 = focal):
      agent_indices (N_a,) int rows of ``scenario.positions``; agent_types (N_a,) str;
      agent_features (N_a, T_obs, 4): ``[dx, dy, valid, t_rel]`` per step, ``dx, dy`` the displacement
        from the previous step (0 where either step is unobserved, and at step 0), ``t_rel`` seconds
        relative to the present (<= 0);
      agent_history (N_a, T_obs, 2) positions (0 where unobserved); agent_history_valid (N_a, T_obs) bool;
      agent_positions (N_a, 2) present positions (row 0 is (0, 0));
      focal_future (T_f, 2) ground truth (0 where unobserved); focal_future_valid (T_f,) bool.

    Lane graph (N_l nodes, one per resampled centerline step):
      lane_nodes (N_l, 2) midpoints ``v_i``; lane_dv (N_l, 2) step vectors ``dv_i`` (direction of travel);
      lane_is_intersection (N_l,) bool; lane_node_lane (N_l,) int index into lane_ids (n_lanes,) int;
      lane_pre[k], lane_suc[k]: CSR (N_l, N_l) float 0/1 for dilation ``lane_dilations[k]``:
        ``lane_pre[k][u, v] = 1`` iff v is reached from u by exactly sigma predecessor steps (so row u
        of ``lane_pre[k] @ U`` sums over u's sigma-th predecessors, as LaneGCN); ``lane_suc[k] =
        lane_pre[k].T``; lane_left / lane_right: CSR (N_l, N_l), ``[u, v] = 1`` iff v is the nearest node
        of u's left (right) neighbour lane and lies within ``lateral_max_distance``.

    Drivable-area lattice (N_d nodes, E directed edges):
      da_grid: the lattice as a ``Grid`` (extent of the fine grid, spacing ``da_resolution``);
      da_cells (N_d, 2) int lattice (row, col); da_nodes (N_d, 2) positions;
      da_edges (2, E) int (row 0 source, row 1 destination; every edge in both directions);
      da_edge_dilation (E,) int index into da_dilations.

    Grids: fine_grid (H, W) and coarse_grid (H/4, W/4) ``Grid`` objects;
      adaptor_index (H*W,) int: nearest DA node of each fine cell (row-major, cell ``r*W + c``) or -1 where
        it is farther than ``adaptor_max_distance`` (ties at exactly the distance count as inside).
      demo_cells (horizon, 2) int coarse cells of the quantized focal future, starting at the agent's
        cell, padded by repeating the last cell like ``sample_plans``; demo_length int (1 if no future).
    """
    scenario_id: str
    origin: np.ndarray
    rotation: np.ndarray
    heading: float
    agent_indices: np.ndarray
    agent_types: np.ndarray
    agent_features: np.ndarray
    agent_history: np.ndarray
    agent_history_valid: np.ndarray
    agent_positions: np.ndarray
    focal_future: np.ndarray
    focal_future_valid: np.ndarray
    lane_ids: np.ndarray
    lane_nodes: np.ndarray
    lane_dv: np.ndarray
    lane_is_intersection: np.ndarray
    lane_node_lane: np.ndarray
    lane_dilations: tuple
    lane_pre: tuple
    lane_suc: tuple
    lane_left: sparse.csr_matrix
    lane_right: sparse.csr_matrix
    da_grid: Grid
    da_cells: np.ndarray
    da_nodes: np.ndarray
    da_dilations: tuple
    da_edges: np.ndarray
    da_edge_dilation: np.ndarray
    fine_grid: Grid
    coarse_grid: Grid
    adaptor_index: np.ndarray
    demo_cells: np.ndarray
    demo_length: int

    def to_agent_frame(self, xy) -> np.ndarray:
        """(..., 2) world metres -> (..., 2) agent frame."""
        return (np.asarray(xy, dtype=np.float64) - self.origin) @ self.rotation.T

    def to_world_frame(self, xy) -> np.ndarray:
        """(..., 2) agent frame (e.g. predictions (K, T, 2)) -> (..., 2) world metres."""
        return np.asarray(xy, dtype=np.float64) @ self.rotation + self.origin


# ---------------------------------------------------------------------------------------- frame + agents

def agent_frame(scenario: Scenario, config: PreprocessConfig):
    """Origin, rotation (2, 2) and heading of the agent-centric frame of ``scenario``'s focal agent.

    Heading: direction of the displacement from the last observed position at least
    ``heading_lookback`` steps before the present to the present; the recorded heading when that
    displacement is shorter than ``min_heading_displacement`` (slow or parked) or does not exist.
    """
    f, present = scenario.focal_index, scenario.n_observed - 1
    origin = scenario.positions[f, present].astype(np.float64)
    earlier = np.flatnonzero(scenario.valid[f, :max(present - config.heading_lookback + 1, 0)])
    heading = float(scenario.headings[f, present])
    if earlier.size:
        displacement = origin - scenario.positions[f, earlier[-1]]
        if np.hypot(*displacement) >= config.min_heading_displacement:
            heading = float(np.arctan2(displacement[1], displacement[0]))
    c, s = np.cos(heading), np.sin(heading)
    rotation = np.array([[c, s], [-s, c]])       # rotates the heading onto +x
    return origin, rotation, heading


def _agents(scenario, config, origin, rotation):
    present, f = scenario.n_observed - 1, scenario.focal_index
    valid = np.asarray(scenario.valid, dtype=bool)
    local = np.where(valid[..., None], (scenario.positions - origin) @ rotation.T, 0.0)   # N,T,2
    near = valid[:, present] & (np.hypot(local[:, present, 0], local[:, present, 1]) <= config.agent_radius)
    others = np.flatnonzero(near & (np.arange(scenario.n_agents) != f))
    rows = np.concatenate([[f], others]).astype(np.int64)
    hist, hist_valid = local[rows, :scenario.n_observed], valid[rows, :scenario.n_observed]
    step_valid = np.zeros_like(hist_valid)
    step_valid[:, 1:] = hist_valid[:, 1:] & hist_valid[:, :-1]
    disp = np.zeros_like(hist)
    disp[:, 1:] = hist[:, 1:] - hist[:, :-1]
    disp = np.where(step_valid[..., None], disp, 0.0)
    t_rel = np.asarray(scenario.timestamps[:scenario.n_observed], dtype=np.float64)
    t_rel = np.broadcast_to(t_rel - t_rel[present], hist_valid.shape)
    features = np.concatenate([disp, hist_valid[..., None].astype(np.float64), t_rel[..., None]], axis=-1)
    return dict(agent_indices=rows, agent_types=np.asarray(scenario.object_types, dtype=str)[rows],
                agent_features=features, agent_history=hist, agent_history_valid=hist_valid,
                agent_positions=hist[:, present].copy(),
                focal_future=local[f, scenario.n_observed:], focal_future_valid=valid[f, scenario.n_observed:])


# -------------------------------------------------------------------------------------------- lane graph

def _binarise(m):
    m = sparse.csr_matrix(m, dtype=np.float64)
    m.sum_duplicates()
    m.data[:] = 1.0
    m.eliminate_zeros()
    return m


def dilated_powers(adjacency, dilations):
    """``[binarise(A^d) for d in dilations]`` by repeated squaring (LaneGCN's dilated LaneConv graph)."""
    squares = [_binarise(adjacency)]
    while 2 ** len(squares) <= max(dilations):
        squares.append(_binarise(squares[-1] @ squares[-1]))
    powers = []
    for d in dilations:
        result = None
        for bit, square in enumerate(squares):
            if d >> bit & 1:
                result = square if result is None else _binarise(result @ square)
        powers.append(result)
    return powers


def _lanes(scenario, config, origin, rotation):
    lanes = [scenario.map.lanes[k] for k in sorted(scenario.map.lanes)]
    empty = sparse.csr_matrix((0, 0))
    out = dict(lane_ids=np.array([l.id for l in lanes], dtype=np.int64), lane_nodes=np.zeros((0, 2)),
               lane_dv=np.zeros((0, 2)), lane_is_intersection=np.zeros(0, bool),
               lane_node_lane=np.zeros(0, np.int64), lane_dilations=config.lane_dilations,
               lane_pre=(empty,) * len(config.lane_dilations), lane_suc=(empty,) * len(config.lane_dilations),
               lane_left=empty, lane_right=empty)
    if not lanes:
        return out
    points, n_steps = resample_polylines_by_spacing([(np.asarray(l.centerline) - origin) @ rotation.T for l in lanes],
                                                    config.lane_spacing)
    node_lane = np.repeat(np.arange(len(lanes)), n_steps)
    point_first = np.cumsum(n_steps + 1) - (n_steps + 1)
    a = point_first[node_lane] + (np.arange(node_lane.size) - np.repeat(np.cumsum(n_steps) - n_steps, n_steps))
    nodes, dv = 0.5 * (points[a] + points[a + 1]), points[a + 1] - points[a]
    node_first = np.cumsum(n_steps) - n_steps
    node_last = node_first + n_steps - 1

    # 1-step predecessor relation pre[u, v] = 1 iff v directly precedes u (within a lane and across lanes)
    index_of = {l.id: j for j, l in enumerate(lanes)}
    pairs = {(index_of[l.id], index_of[s]) for l in lanes for s in l.successors if s in index_of}
    pairs |= {(index_of[p], index_of[l.id]) for l in lanes for p in l.predecessors if p in index_of}
    before, after = np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2).T
    within = np.flatnonzero(node_lane[1:] == node_lane[:-1])
    u = np.concatenate([within + 1, node_first[after]])
    v = np.concatenate([within, node_last[before]])
    n_all = node_lane.size
    pre = sparse.csr_matrix((np.ones(u.size), (u, v)), shape=(n_all, n_all))

    keep = np.flatnonzero(np.hypot(nodes[:, 0], nodes[:, 1]) <= config.lane_radius)
    pre = pre[keep][:, keep]
    nodes, dv, node_lane = nodes[keep], dv[keep], node_lane[keep]
    pre_powers = dilated_powers(pre, config.lane_dilations)

    # left / right: nearest node of the neighbour lane. The lane index is a third coordinate scaled by
    # more than the search radius, so a single KD-tree query can only land on the neighbour lane.
    scale = 2.0 * config.lateral_max_distance + 1.0
    tree = cKDTree(np.column_stack([nodes, node_lane * scale])) if keep.size else None
    lateral = []
    for side in ("left_neighbor", "right_neighbor"):
        neighbour_lane = np.array([index_of.get(getattr(l, side), -1) for l in lanes])[node_lane]
        rows = np.flatnonzero(neighbour_lane >= 0)
        cols = np.full(rows.size, keep.size)
        if rows.size:
            _, cols = tree.query(np.column_stack([nodes[rows], neighbour_lane[rows] * scale]),
                                 distance_upper_bound=config.lateral_max_distance)
        hit = cols < keep.size
        lateral.append(sparse.csr_matrix((np.ones(hit.sum()), (rows[hit], cols[hit])),
                                         shape=(keep.size, keep.size)))
    out.update(lane_nodes=nodes, lane_dv=dv, lane_node_lane=node_lane,
               lane_is_intersection=np.array([l.is_intersection for l in lanes], dtype=bool)[node_lane],
               lane_pre=tuple(pre_powers), lane_suc=tuple(p.T.tocsr() for p in pre_powers),
               lane_left=lateral[0], lane_right=lateral[1])
    return out


# -------------------------------------------------------------------------------- drivable-area lattice

def _inside_any(points, polygons):
    """(M,) bool: points inside at least one polygon (bounding-box prefilter, then Path.contains_points)."""
    inside = np.zeros(len(points), dtype=bool)
    for poly in polygons:
        lo, hi = poly.min(axis=0), poly.max(axis=0)
        box = np.flatnonzero(np.all((points >= lo) & (points <= hi), axis=1) & ~inside)
        if box.size:
            inside[box] = Path(poly).contains_points(points[box])
    return inside


def _drivable_lattice(scenario, config, origin, rotation, fine):
    side = fine.height * fine.resolution, fine.width * fine.resolution
    da_grid = Grid(int(round(side[0] / config.da_resolution)), int(round(side[1] / config.da_resolution)),
                   config.da_resolution, fine.origin)
    centres = da_grid.cell_centers().reshape(-1, 2)
    drivable = _inside_any(centres, [(p - origin) @ rotation.T for p in scenario.map.drivable_areas])
    drivable &= ~_inside_any(centres, [(p - origin) @ rotation.T for p in scenario.blocked_regions])
    index_image = np.where(drivable, np.cumsum(drivable) - 1, -1).reshape(da_grid.shape)   # node id or -1
    rows, cols = np.divmod(np.flatnonzero(drivable), da_grid.width)
    h, w = da_grid.shape
    src, dst, dil = [], [], []
    for k, d in enumerate(config.da_dilations):
        for dr, dc in EIGHT_NEIGHBOURS * d:
            # source block and the destination block shifted by (dr, dc), both inside the image
            r0, r1, c0, c1 = max(0, -dr), h - max(0, dr), max(0, -dc), w - max(0, dc)
            if r1 <= r0 or c1 <= c0:
                continue
            a = index_image[r0:r1, c0:c1]
            b = index_image[r0 + dr:r1 + dr, c0 + dc:c1 + dc]
            both = (a >= 0) & (b >= 0)
            src.append(a[both]), dst.append(b[both]), dil.append(np.full(both.sum(), k))
    edges = np.stack([np.concatenate(src + [[]]), np.concatenate(dst + [[]])]).astype(np.int64)
    return dict(da_grid=da_grid, da_cells=np.stack([rows, cols], axis=1), da_nodes=centres[drivable],
                da_dilations=config.da_dilations, da_edges=edges,
                da_edge_dilation=np.concatenate(dil + [[]]).astype(np.int64))


def adaptor_indices(da_nodes, fine: Grid, max_distance: float) -> np.ndarray:
    """(H*W,) int: nearest DA node of every fine cell centre (row-major), -1 beyond ``max_distance``."""
    if len(da_nodes) == 0:
        return np.full(fine.height * fine.width, -1, dtype=np.int64)
    _, index = cKDTree(da_nodes).query(fine.cell_centers().reshape(-1, 2),
                                       distance_upper_bound=max_distance + 1e-9)
    return np.where(index < len(da_nodes), index, -1).astype(np.int64)    # misses come back as N_d


# -------------------------------------------------------------------------------------- demonstration

def demonstration(future_xy, coarse: Grid, horizon: int, scenario_id: str = ""):
    """Quantize the focal future (agent frame) into coarse cells padded to ``horizon`` (Sec. 3.4).

    The agent's present position (the origin) is prepended, so the plan starts at the agent's cell;
    ``quantize_trajectory`` joins cells 8-connected, erases loops and cuts where the path leaves the grid.
    Returns (demo_cells (horizon, 2) int, demo_length int); a plan longer than ``horizon`` is cut.
    """
    if not coarse.inside(coarse.cell_of(np.zeros((1, 2))))[0]:
        raise ValueError(f"Scenario {scenario_id}: the focal agent (agent-frame origin) lies off the "
                         f"coarse grid with extent {coarse.extent}")
    plan = quantize_trajectory(np.vstack([np.zeros((1, 2)), future_xy]), coarse)
    cells, lengths = pad_plans([plan], horizon)
    return cells[0], int(lengths[0])


# ------------------------------------------------------------------------------------------- pipeline

def preprocess(scenario: Scenario, config: PreprocessConfig = PreprocessConfig(), timings=None) -> SceneInputs:
    """Scenario -> SceneInputs (see the class docstring for every field and shape).

    ``timings``: optional dict that receives the seconds spent in each stage (validate, frame, agents,
    lanes, drivable, adaptor, demo). The scenario is checked first with ``validate_scenario`` (ValueError
    naming the field on malformed input).
    """
    clock = [time.perf_counter()]

    def lap(name):
        now = time.perf_counter()
        if timings is not None:
            timings[name] = timings.get(name, 0.0) + now - clock[0]
        clock[0] = now

    validate_scenario(scenario)
    lap("validate")
    origin, rotation, heading = agent_frame(scenario, config)
    lap("frame")
    agents = _agents(scenario, config, origin, rotation)
    lap("agents")
    lanes = _lanes(scenario, config, origin, rotation)
    lap("lanes")
    fine = Grid.centered(config.grid_size, config.grid_resolution, config.grid_center)
    coarse = fine.coarsen(config.coarse_factor)
    drivable = _drivable_lattice(scenario, config, origin, rotation, fine)
    lap("drivable")
    adaptor = adaptor_indices(drivable["da_nodes"], fine, config.adaptor_max_distance)
    lap("adaptor")
    future = agents["focal_future"][agents["focal_future_valid"]]
    demo_cells, demo_length = demonstration(future, coarse, config.horizon, scenario.scenario_id)
    lap("demo")
    return SceneInputs(scenario_id=scenario.scenario_id, origin=origin, rotation=rotation, heading=heading,
                       **agents, **lanes, **drivable, fine_grid=fine, coarse_grid=coarse,
                       adaptor_index=adaptor, demo_cells=demo_cells, demo_length=int(demo_length))


def prepare_scenes(scenarios, config: PreprocessConfig, t_f: int):
    """Preprocess ``scenarios``; keep those with a fully observed future of ``t_f`` steps whose focal agent
    is on the grid. Returns (scenes, kept scenarios, skipped: dict reason -> count); a scenario that
    ``preprocess`` refuses counts under the first 60 characters of its message before the first colon."""
    scenes, kept, skipped = [], [], {}
    for scenario in scenarios:
        try:
            scene = preprocess(scenario, config)
        except ValueError as exc:
            reason = str(exc).split(":")[0][:60]
            skipped[reason] = skipped.get(reason, 0) + 1
            continue
        if len(scene.focal_future_valid) < t_f or not np.all(scene.focal_future_valid[:t_f]):
            skipped["future not fully observed"] = skipped.get("future not fully observed", 0) + 1
            continue
        scenes.append(scene)
        kept.append(scenario)
    return scenes, kept, skipped
