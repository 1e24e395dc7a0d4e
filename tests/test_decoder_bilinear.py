"""Bilinear sampling of a grid map at metric points == torch grid_sample (zeros, align_corners=False)."""
import numpy as np
import pytest

from gradcheck import assert_close, numerical_grad, readonly, rel_error, torch_grads
from goirl_ref.decoder.bilinear import bilinear_sample_backward, bilinear_sample_forward
from goirl_ref.irl.grid import Grid

GRID = Grid(5, 7, 1.5, (-4.0, -3.0))        # 5 rows (+y) x 7 cols (+x), not square, off-centre


def away_from_kinks(rng, b, p, grid, margin=0.5):
    """Random points covering the grid and a band outside it, kept off the cell-centre lines."""
    x0, y0 = grid.origin
    u = rng.uniform(-1.8, grid.width + 0.8, size=(b, p))       # continuous column coordinate
    v = rng.uniform(-1.8, grid.height + 0.8, size=(b, p))
    frac_ok = lambda a: np.abs(a - np.round(a)) > 0.05          # noqa: E731
    u = np.where(frac_ok(u), u, u + 0.3)
    v = np.where(frac_ok(v), v, v + 0.3)
    return np.stack([x0 + (u + 0.5) * grid.resolution, y0 + (v + 0.5) * grid.resolution], axis=-1)


def torch_sample(torch, features, points, grid=GRID):
    x0, y0 = grid.origin
    xn = 2 * (points[..., 0] - x0) / (grid.width * grid.resolution) - 1
    yn = 2 * (points[..., 1] - y0) / (grid.height * grid.resolution) - 1
    g = torch.stack([xn, yn], dim=-1)[:, None]
    out = torch.nn.functional.grid_sample(features, g, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out[:, :, 0].permute(0, 2, 1)


def test_matches_grid_sample_forward_and_backward(torch, rng):
    features = rng.normal(size=(2, 3, 5, 7))
    points = away_from_kinks(rng, 2, 40, GRID)
    dout = rng.normal(size=(2, 40, 3))
    values, cache = bilinear_sample_forward(features, points, GRID)
    dfeat, dpts = bilinear_sample_backward(readonly(dout), cache)
    out_t, grads = torch_grads(lambda features, points: torch_sample(torch, features, points),
                               {"features": features, "points": points}, dout, torch)
    assert_close(values, out_t, name="values")
    assert_close(dfeat, grads["features"], name="dfeatures")
    assert_close(dpts, grads["points"], name="dpoints")


def test_finite_differences(rng):
    features = rng.normal(size=(2, 2, 5, 7))
    points = away_from_kinks(rng, 2, 6, GRID)
    dout = rng.normal(size=(2, 6, 2))
    _, cache = bilinear_sample_forward(features, points, GRID)
    dfeat, dpts = bilinear_sample_backward(dout, cache)
    assert rel_error(dpts, numerical_grad(lambda p: bilinear_sample_forward(features, p, GRID)[0], points, dout)) < 1e-7
    assert rel_error(dfeat, numerical_grad(lambda f: bilinear_sample_forward(f, points, GRID)[0], features, dout)) < 1e-7


def test_cell_centres_read_exact_values_and_outside_is_zero(rng):
    features = rng.normal(size=(1, 4, 5, 7))
    centres = GRID.cell_centers().reshape(1, -1, 2)                      # (row, col) order, row-major
    values, _ = bilinear_sample_forward(features, centres, GRID)
    np.testing.assert_allclose(values[0], features[0].transpose(1, 2, 0).reshape(-1, 4), rtol=0, atol=1e-14)
    far = np.array([[[-100.0, 0.0], [0.0, 100.0]]])
    np.testing.assert_array_equal(bilinear_sample_forward(features, far, GRID)[0], 0.0)


def test_rejects_mismatched_grid_and_nan():
    with pytest.raises(ValueError, match="grid"):
        bilinear_sample_forward(np.zeros((1, 2, 4, 4)), np.zeros((1, 3, 2)), GRID)
    with pytest.raises(ValueError, match="NaN"):
        bilinear_sample_forward(np.zeros((1, 2, 5, 7)), np.full((1, 3, 2), np.nan), GRID)
