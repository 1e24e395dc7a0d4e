"""Every plot draws on an Agg canvas, adds the expected artists and saves a PNG."""
from dataclasses import replace
import re

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402
from matplotlib.colors import to_rgba  # noqa: E402
from matplotlib.quiver import Quiver  # noqa: E402

from goirl_ref import viz  # noqa: E402
from goirl_ref.irl.grid import Grid  # noqa: E402
from goirl_ref.scene.preprocess import preprocess  # noqa: E402
from goirl_ref.scene.barricade import block  # noqa: E402
from helpers import box, road_scene  # noqa: E402


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _save(ax, tmp_path, name):
    path = tmp_path / f"{name}.png"
    ax.figure.savefig(path, dpi=40)
    assert path.stat().st_size > 1000
    return path


def _line_collections(ax):
    return [c for c in ax.collections if isinstance(c, LineCollection)]


def test_plot_scenario(tmp_path):
    scenario = block(road_scene(theta=0.5), box(5, 9, -2, 2))
    ax = viz.plot_scenario(scenario)
    polys = [c for c in ax.collections if isinstance(c, PolyCollection) and not isinstance(c, LineCollection)]
    assert len(polys) == 2                                             # drivable areas + barricade
    np.testing.assert_allclose(polys[0].get_facecolor()[0], to_rgba(viz.DRIVABLE_COLOR, viz.DRIVABLE_ALPHA))
    assert polys[1].get_hatch() == "///" and len(polys[1].get_paths()) == 1
    assert [t.get_text() for t in ax.texts] == ["STOP"]
    lines = _line_collections(ax)
    assert len(lines) == 4                                             # lanes, others, history, future
    assert len(lines[0].get_segments()) == 7                          # 7 lane centerlines
    assert len(lines[2].get_segments()) == 17                         # focal history: 19 steps minus the gap
    np.testing.assert_allclose(lines[2].get_color()[0], to_rgba(viz.HISTORY_COLOR))
    np.testing.assert_allclose(lines[3].get_color()[0], to_rgba(viz.GROUND_TRUTH_COLOR))
    assert len(lines[3].get_segments()) == 30
    _save(ax, tmp_path, "scenario")
    ax = viz.plot_scenario(scenario, step=30, show_future=False, boundaries=True)
    assert len(_line_collections(ax)) == 4                             # + boundaries, - future
    with pytest.raises(ValueError, match="step"):
        viz.plot_scenario(scenario, step=50)


def test_plot_scene_inputs(tmp_path):
    inputs = preprocess(road_scene())
    ax = viz.plot_scene_inputs(inputs, adjacency="pre", dilation=2)
    lines = _line_collections(ax)
    assert len(lines[0].get_segments()) == inputs.lane_pre[1].nnz
    assert len(ax.collections[0].get_offsets()) == len(inputs.da_nodes)
    _save(ax, tmp_path, "inputs")
    ax = viz.plot_scene_inputs(inputs, adjacency="left", show_drivable=False, show_agents=False)
    assert len(_line_collections(ax)) == 1 and len(_line_collections(ax)[0].get_segments()) == 40
    assert ax.get_title() == "lane graph: left neighbours"
    ax = viz.plot_scene_inputs(inputs, show_lanes=False, show_agents=False, da_dilation=4)
    lines = _line_collections(ax)
    assert len(lines) == 1 and len(lines[0].get_segments()) == (inputs.da_edge_dilation == 2).sum() > 0
    ax = viz.plot_grid_lines(inputs.coarse_grid, ax=ax)
    assert len(_line_collections(ax)) == 3 and len(_line_collections(ax)[1].get_segments()) == 26
    with pytest.raises(ValueError, match="da_dilation"):
        viz.plot_scene_inputs(inputs, da_dilation=3)
    with pytest.raises(ValueError, match="dilation"):
        viz.plot_scene_inputs(inputs, dilation=3)
    with pytest.raises(ValueError, match="adjacency"):
        viz.plot_scene_inputs(inputs, adjacency="up")


def test_plot_grid_feature_and_reward(tmp_path, rng):
    grid = Grid.centered(25, 4.0)
    ax = viz.plot_grid_feature(rng.normal(size=(25, 25)), grid, title="feature")
    assert len(ax.images) == 1 and ax.images[0].get_extent() == list(grid.extent)
    assert len(ax.figure.axes) == 2                                     # + colorbar
    _save(ax, tmp_path, "feature")
    reward = -rng.uniform(0.1, 3.0, size=(25, 25))
    reward[0, 0] = -np.inf
    ax = viz.plot_reward(reward, grid, goal=True, colorbar=False)
    assert ax.get_title() == "goal reward" and ax.images[0].get_array().mask[0, 0]
    _save(ax, tmp_path, "reward")
    with pytest.raises(ValueError, match="shape"):
        viz.plot_grid_feature(np.zeros((10, 10)), grid)


def test_plot_policy(tmp_path, rng):
    grid = Grid.centered(6, 4.0)
    policy = np.zeros((9, 6, 6))
    policy[4] = 1.0                             # always move +col = +x
    policy[4, 2, 3], policy[8, 2, 3] = 0.25, 0.75
    ax = viz.plot_policy(policy, grid)
    quiver = [c for c in ax.collections if isinstance(c, matplotlib.quiver.Quiver)][0]
    assert quiver.N == 36
    np.testing.assert_allclose(quiver.U, np.where(np.arange(36) == 2 * 6 + 3, 1.0, 4.0))
    np.testing.assert_allclose(quiver.V, 0.0)
    dots = ax.collections[-1]
    np.testing.assert_allclose(dots.get_sizes().reshape(6, 6)[2, 3], 40 * 0.75)
    assert dots.get_sizes().sum() == pytest.approx(30.0)
    _save(ax, tmp_path, "policy")
    with pytest.raises(ValueError, match="policy"):
        viz.plot_policy(policy[:8], grid)


def test_plot_plans(tmp_path):
    grid = Grid.centered(25, 4.0)
    cells = np.tile(np.array([12, 12]), (3, 5, 1))
    cells[0, 1:, 1] = [13, 14, 15, 15]                 # length 4
    cells[1, 1:, 0] = [13, 13, 13, 13]                 # length 2
    lengths = np.array([4, 2, 1])
    ax = viz.plot_plans(cells, lengths, grid, jitter=0.2)
    assert len(_line_collections(ax)[0].get_segments()) == 3 + 1 + 0
    _save(ax, tmp_path, "plans")
    with pytest.raises(ValueError, match="cells"):
        viz.plot_plans(cells[0], lengths, grid)


def test_plot_predictions(tmp_path, rng):
    t = np.linspace(0, 1, 30)[:, None]
    pred = np.stack([np.hstack([30 * t, k * 5 * t ** 2]) for k in range(6)])
    prob = np.array([0.4, 0.25, 0.15, 0.1, 0.06, 0.04])
    history = np.stack([np.linspace(-19, 0, 20), np.zeros(20)], axis=1)
    ax = viz.plot_predictions(pred, prob, history=history, ground_truth=pred[1] + 0.5)
    lines = _line_collections(ax)[0]
    alpha = lines.get_colors()[:, 3]
    assert len(lines.get_segments()) == 6 and np.all(np.diff(alpha) < 0) and alpha[0] == pytest.approx(1.0)
    assert [t.get_text() for t in ax.texts] == ["0.40", "0.25", "0.15", "0.10", "0.06", "0.04"]
    assert [tuple(np.round(to_rgba(l.get_color()), 6)) for l in ax.lines] == [
        tuple(np.round(to_rgba(viz.HISTORY_COLOR), 6)), tuple(np.round(to_rgba(viz.GROUND_TRUTH_COLOR), 6))]
    _save(ax, tmp_path, "predictions")
    with pytest.raises(ValueError, match="NaN"):
        viz.plot_predictions(pred * np.nan, prob)


def test_composes_on_one_axis(tmp_path):
    inputs = preprocess(road_scene())
    fig, ax = plt.subplots()
    out = viz.plot_scene_inputs(inputs, ax=ax)
    out = viz.plot_plans(inputs.demo_cells[None], np.array([inputs.demo_length]), inputs.coarse_grid, ax=out)
    assert out is ax and len(fig.axes) == 1
    _save(ax, tmp_path, "composed")


# ------------------------------------------------------------------------ projector panels

def _six_modes(rng):
    """(6, 30, 2) predictions fanning out from the agent and unsorted probabilities summing to 1."""
    t = np.linspace(0.1, 1, 30)[:, None]
    pred = np.stack([np.hstack([30 * t, (k - 2.5) * 4 * t ** 2]) for k in range(6)])
    prob = rng.dirichlet(np.ones(6))
    return pred, prob


def _legend_texts(ax):
    return [t.get_text() for t in ax.get_legend().get_texts()]


def test_lane_centerlines_rebuild_the_lanes():
    inputs = preprocess(road_scene())
    lines = viz.lane_centerlines(inputs)
    assert len(lines) == len(np.unique(inputs.lane_node_lane)) == 7
    assert [len(l) for l in lines] == list(np.bincount(inputs.lane_node_lane) + 1)     # nodes + 1 points
    np.testing.assert_allclose(lines[0][[0, -1]], [[-40, 0], [0, 0]], atol=1e-9)       # lane 1 of road_scene
    np.testing.assert_allclose(lines[6][[0, -1]], [[10, 10], [10, 40]], atol=1e-9)     # lane 7
    # the nodes 5..9 of lane 1 dropped (as lane_radius drops nodes): two pieces of 5 and 10 nodes
    keep = np.ones(len(inputs.lane_nodes), bool)
    keep[5:10] = False
    cut = replace(inputs, lane_nodes=inputs.lane_nodes[keep], lane_dv=inputs.lane_dv[keep],
                  lane_node_lane=inputs.lane_node_lane[keep])
    pieces = viz.lane_centerlines(cut)
    assert len(pieces) == 8 and [len(l) for l in pieces[:2]] == [6, 11]
    np.testing.assert_allclose(pieces[0][-1], lines[0][5], atol=1e-9)
    np.testing.assert_allclose(pieces[1][0], lines[0][10], atol=1e-9)


def test_scene_source_and_maneuver():
    uuid = "0a1b2c3d-0000-4e5f-8a9b-0123456789ab"
    assert viz.scene_source("syn-t_junction-0123456789-004") == "t_junction"
    assert viz.scene_source("syn-y_split-abcdef0123-117") == "y_split"
    assert viz.scene_source(uuid) == f"Argoverse 2 {uuid}"
    assert viz.scene_source(f"{uuid}_040_{uuid}") == f"Argoverse 2 log {uuid}\nsweep 040, track {uuid}"  # a window
    assert viz.scene_source("syn-real_map-0123456789-004") == "real_map (Argoverse 2 map crop)"
    assert viz.scene_source("traffic-0123456789-004") == "traffic-0123456789-004"
    assert viz.scene_source("syn-road_040_9f1-0123456789-004") == "syn-road_040_9f1-0123456789-004"   # not a window
    straight = preprocess(road_scene())
    assert viz.ground_truth_maneuver(straight) == "straight"
    a = np.arange(1, 31) / 15.0                     # 1 m per step on a 15-m circle to the left: 115 degrees
    left = preprocess(road_scene(future=np.stack([15 * np.sin(a), 15 - 15 * np.cos(a)], axis=1)))
    assert viz.ground_truth_maneuver(left) == "left"
    assert viz.scene_title(left, "GoIRL") == "GoIRL\nroad\nground truth: left turn"
    hidden = replace(straight, focal_future_valid=np.r_[straight.focal_future_valid[:-1], False])
    assert viz.ground_truth_maneuver(hidden) is None
    assert viz.scene_title(hidden) == "road\nground truth: not fully observed"
    window = replace(straight, scenario_id=f"{uuid}_040_{uuid}")
    assert viz.scene_title(window, "CV-6").split("\n") == ["CV-6", f"Argoverse 2 log {uuid}",
                                                           f"sweep 040, track {uuid}", "ground truth: straight"]


def test_example_scenes_show_each_manoeuvre_first():
    straight = preprocess(road_scene())
    a = np.arange(1, 31) / 15.0
    left = preprocess(road_scene(future=np.stack([15 * np.sin(a), 15 - 15 * np.cos(a)], axis=1)))
    junction = replace(straight, scenario_id="syn-t_junction-0123456789-004")
    hidden = replace(straight, focal_future_valid=np.r_[straight.focal_future_valid[:-1], False])
    scenes = [straight, straight, left, junction, left, hidden]
    assert viz.example_scenes(scenes, 2) == [0, 2]                     # straight, left
    assert viz.example_scenes(scenes, 3) == [0, 2, 5]                  # + not fully observed
    assert viz.example_scenes(scenes, 4) == [0, 2, 3, 5]               # + straight on a new layout
    assert viz.example_scenes(scenes, 5) == [0, 1, 2, 3, 5]            # + the rest in order
    assert viz.example_scenes(scenes, 10) == list(range(6)) and viz.example_scenes([], 4) == []


def test_plot_prediction_scene(tmp_path, rng):
    inputs = preprocess(road_scene())
    pred, prob = _six_modes(rng)
    ax = viz.plot_prediction_scene(inputs, pred, prob, ground_truth=inputs.focal_future, method="GoIRL")
    assert ax.get_title() == "GoIRL\nroad\nground truth: straight"
    texts = _legend_texts(ax)
    assert texts[:2] == ["history", "ground truth"] and texts[-1] == "lane centerline" and len(texts) == 9
    shown = [float(re.fullmatch(r"mode (\d) \(p=(0\.\d\d)\)", t)[2]) for t in texts[2:8]]
    assert [t[:6] for t in texts[2:8]] == [f"mode {k}" for k in range(1, 7)]
    np.testing.assert_allclose(shown, np.sort(prob)[::-1], atol=0.005)               # ranked, 2 decimals
    assert abs(sum(shown) - 1.0) <= 6 * 0.005
    lanes, modes = _line_collections(ax)
    assert len(lanes.get_segments()) == len(np.unique(inputs.lane_node_lane)) == 7
    np.testing.assert_allclose(lanes.get_color()[0], to_rgba(viz.CENTERLINE_COLOR))
    arrows = [c for c in ax.collections if isinstance(c, Quiver)][0]
    assert arrows.N == 6                                                               # lane 6: an intersection
    np.testing.assert_allclose(np.hypot(arrows.U, arrows.V), 3.0)
    np.testing.assert_allclose([arrows.U[0], arrows.V[0]], [3.0, 0.0], atol=1e-9)      # lane 1 runs along +x
    np.testing.assert_allclose([arrows.U[5], arrows.V[5]], [0.0, 3.0], atol=1e-9)      # lane 7 along +y
    np.testing.assert_allclose(arrows.get_offsets()[5], [10.0, 25.0], atol=1.0)        # at its middle
    np.testing.assert_allclose(arrows.get_offsets()[0], [-15.0, 0.0], atol=1.0)       # the middle of x in [-30, 0]
    near = viz.plot_lane_centerlines(inputs, view=(-10, 10, -5, 5))                    # a 20-m panel at the agent
    shown = [c for c in near.collections if isinstance(c, Quiver)][0]
    np.testing.assert_allclose(shown.get_offsets(), [[-5, 0], [5, 0], [-5, 3.5], [5, 3.5]], atol=1.0)  # 10 m each
    fewer = viz.plot_lane_centerlines(inputs, min_arrow_length=35.0)                 # lanes 1-4: 40 m, 5: 34 m, 7: 30 m
    assert [c for c in fewer.collections if isinstance(c, Quiver)][0].N == 4
    order = np.argsort(-prob)
    np.testing.assert_allclose(modes.get_segments()[0], pred[order[0]])                # likeliest first
    assert np.all(np.diff(modes.get_linewidths()) < 0) and np.all(np.diff(modes.get_colors()[:, 3]) < 0)
    handles = ax.get_legend().legend_handles
    np.testing.assert_allclose([h.get_linewidth() for h in handles[2:8]], modes.get_linewidths())
    np.testing.assert_allclose([h.get_color() for h in handles[2:8]], modes.get_colors())
    image = ax.images[0].get_array()
    assert (~image.mask).sum() == len(inputs.da_nodes)                                 # one filled cell per DA node
    assert ax.get_xlim() == (-30.0, 50.0) and ax.get_ylim() == (-40.0, 40.0)
    _save(ax, tmp_path, "prediction_scene")
    bare = preprocess(road_scene(lanes=False))                                         # no lanes: no lines, no arrows
    ax = viz.plot_prediction_scene(bare, pred, prob, view=(-10, 10, -5, 5))
    assert len(_line_collections(ax)[0].get_segments()) == 0 and ax.get_xlim() == (-10.0, 10.0)
    assert not [c for c in ax.collections if isinstance(c, Quiver)]
    assert _legend_texts(ax)[-1] == "mode 6 (p=%.2f)" % prob.min()                     # no lane-centerline entry
    with pytest.raises(ValueError, match="view"):
        viz.plot_prediction_scene(inputs, pred, prob, view=(0, 10, 5))
    with pytest.raises(ValueError, match="view"):
        viz.plot_prediction_scene(inputs, pred, prob, view=(10, 0, -5, 5))
    with pytest.raises(ValueError, match="region"):
        viz.plot_prediction_scene(inputs, pred, prob, region=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="NaN"):
        viz.plot_prediction_scene(inputs, pred, prob * np.nan)


def test_fit_view_is_a_square_around_the_points():
    track = np.array([[-20.0, 0.0], [0.0, 0.0]])
    fan = np.array([[[0.0, 0.0], [30.0, 8.0]], [[0.0, 0.0], [20.0, -12.0]]])          # (K, T, 2)
    assert viz.fit_view(track, fan) == (-26.0, 36.0, -33.0, 29.0)                  # 50-m span + 6 m a side
    assert viz.fit_view(track, min_size=40.0) == (-30.0, 10.0, -20.0, 20.0)        # 20 m: widened to 40
    assert viz.fit_view(np.ones((3, 2)), margin=1.0, min_size=0.0) == (0.0, 2.0, 0.0, 2.0)
    with pytest.raises(ValueError, match="finite"):
        viz.fit_view(np.array([[0.0, np.nan]]))
    with pytest.raises(ValueError, match="finite"):
        viz.fit_view()


def _blocked_pair():
    region = box(5, 9, -2, 2)
    return preprocess(road_scene()), preprocess(block(road_scene(), region)), region


def test_plot_prediction_scene_with_a_block(rng):
    before, after, region = _blocked_pair()
    pred, prob = _six_modes(rng)
    ax = viz.plot_prediction_scene(after, pred, prob, region=region, method="GoIRL: blocked")
    polys = [c for c in ax.collections if type(c) is PolyCollection]
    assert len(polys) == 1 and polys[0].get_hatch() == "///" and polys[0].get_label() == "blocked region"
    np.testing.assert_allclose(polys[0].get_paths()[0].vertices[:4], region)
    assert [t.get_text() for t in ax.texts] == ["STOP"]
    texts = _legend_texts(ax)
    assert texts[0] == "history" and texts[-2:] == ["lane centerline", "blocked region"] and len(texts) == 9
    assert (~ax.images[0].get_array().mask).sum() == len(after.da_nodes) < len(before.da_nodes)
    ax = viz.plot_prediction_scene(before, pred, prob, region=region, region_active=False)
    polys = [c for c in ax.collections if type(c) is PolyCollection]
    assert polys[0].get_hatch() is None and polys[0].get_linestyle()[0][1] is not None   # dashed outline
    assert len(ax.texts) == 0 and _legend_texts(ax)[-1] == "region blocked later"


def test_write_figures(tmp_path, rng, monkeypatch):
    made = []

    class Recorded(viz.Figure):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)
    monkeypatch.setattr(viz, "Figure", Recorded)
    before, after, region = _blocked_pair()
    pred, prob = _six_modes(rng)
    preds = {"GoIRL": (np.stack([pred] * 2), np.stack([prob] * 2)),
             "CV (K=1)": (pred[None, :1].repeat(2, 0), np.ones((2, 1))),
             "CV-6": (np.stack([pred[::-1]] * 2), np.stack([prob[::-1]] * 2))}
    examples = {"regions": [region], "before": [before], "after": [after],
                "GoIRL": (pred[None], prob[None], pred[None], prob[None]),
                "BC (agent)": (pred[None], prob[None], pred[None], prob[None]), "CV-6": (pred[None], prob[None])}
    paths = viz.write_figures(tmp_path, [before, before], preds, examples, n_examples=3)
    assert [p.name for p in paths] == ["predictions.png", "barricade.png"]
    assert all(p.stat().st_size > 1000 for p in paths)
    grid, barricade = made
    assert [ax.get_title() for ax in grid.axes] == ["GoIRL\nroad\nground truth: straight"] * 2 + [
        "CV-6\nroad\nground truth: straight"] * 2                                       # K=1 rows left out
    assert all(len(_legend_texts(ax)) == 9 for ax in grid.axes)
    view = viz.fit_view(before.agent_history[0], before.focal_future, pred)          # both rows' modes: pred
    assert all(ax.get_xlim() == view[:2] and ax.get_ylim() == view[2:] for ax in grid.axes)
    assert [ax.get_title().split("\n")[0] for ax in barricade.axes] == [
        "GoIRL: before", "GoIRL: blocked", "BC (agent): before", "BC (agent): blocked"]
    pair = viz.fit_view(before.agent_history[0], region, pred)
    assert all(ax.get_xlim() == pair[:2] and ax.get_ylim() == pair[2:] for ax in barricade.axes)
    hatches = [[c.get_hatch() for c in ax.collections if type(c) is PolyCollection] for ax in barricade.axes]
    assert hatches == [[None], ["///"], [None], ["///"]]
    assert [_legend_texts(ax)[1] for ax in barricade.axes] == ["ground truth", "mode 1 (p=%.2f)" % prob.max()] * 2
    made.clear()
    paths = viz.write_figures(tmp_path, [before, before], preds, None, methods=("CV-6", "BC (agent)", "GoIRL"))
    assert [p.name for p in paths] == ["predictions.png"] and len(made) == 1
    assert [ax.get_title().split("\n")[0] for ax in made[0].axes] == ["CV-6"] * 2 + ["GoIRL"] * 2   # in that order
    with pytest.raises(ValueError, match="none of the methods"):
        viz.write_figures(tmp_path, [before], preds, None, methods=("CV (K=1)", "BC (agent)"))


def test_plot_region_and_zoom_to(tmp_path):
    square = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 2.0], [0.0, 2.0]])
    ax = viz.plot_region(square)
    polygons = [c for c in ax.collections if isinstance(c, PolyCollection)]
    assert len(polygons) == 1 and polygons[0].get_hatch() == "///"
    np.testing.assert_allclose(polygons[0].get_paths()[0].vertices[:4], square)
    np.testing.assert_allclose(polygons[0].get_edgecolor()[0], to_rgba(viz.BLOCKED_COLOR))
    assert viz.plot_region(square, ax=ax, hatch=False).collections[-1].get_hatch() is None
    out = viz.zoom_to(ax, np.vstack([square, [[np.nan, 0.0]]]), margin=1.0)      # NaN rows are left out
    assert out is ax
    np.testing.assert_allclose(ax.get_xlim(), (-1.0, 5.0))                           # half width 2 + 1
    np.testing.assert_allclose(ax.get_ylim(), (-2.0, 4.0))                           # square around y = 1
    _save(ax, tmp_path, "region")
    with pytest.raises(ValueError, match="polygon"):
        viz.plot_region(square[:2])
    with pytest.raises(ValueError, match="finite"):
        viz.zoom_to(ax, np.full((3, 2), np.nan))
