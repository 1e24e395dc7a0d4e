"""Every plot draws on an Agg canvas, adds the expected artists and saves a PNG."""
import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402
from matplotlib.colors import to_rgba  # noqa: E402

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
