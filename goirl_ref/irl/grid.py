"""The planning grid: cells <-> metres, shared by the MaxEnt core and the scene preprocessing.

Convention: cell ``(row, col)`` covers ``x in [x0 + col*res, x0 + (col+1)*res)`` and
``y in [y0 + row*res, y0 + (row+1)*res)``, with ``(x0, y0) = origin`` the lower-left corner of the
grid. Rows follow +y and columns follow +x, so ``plt.imshow(map, origin="lower", extent=grid.extent)``
draws a (H, W) map in the agent's frame. The paper's fine grid is 100 x 100 at 1 m centred on the
target agent (Sec. 4.1); its MDP runs on the 25 x 25 coarse grid (4 m cells) obtained with
``coarsen(4)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Grid:
    height: int          # H, number of rows (+y)
    width: int           # W, number of columns (+x)
    resolution: float    # metres per cell side
    origin: tuple = (0.0, 0.0)  # (x, y) of the lower-left corner of cell (0, 0)

    def __post_init__(self):
        if int(self.height) <= 0 or int(self.width) <= 0:
            raise ValueError(f"Grid: height and width must be positive, got {self.height} x {self.width}")
        if not np.isfinite(self.resolution) or self.resolution <= 0:
            raise ValueError(f"Grid: resolution must be a positive number of metres, got {self.resolution}")
        if len(self.origin) != 2 or not np.all(np.isfinite(self.origin)):
            raise ValueError(f"Grid: origin must be a finite (x, y) pair, got {self.origin}")
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "resolution", float(self.resolution))
        object.__setattr__(self, "origin", (float(self.origin[0]), float(self.origin[1])))

    @classmethod
    def centered(cls, size: int = 100, resolution: float = 1.0, center=(0.0, 0.0)) -> "Grid":
        """A ``size x size`` grid whose centre is ``center`` (the paper: 100 x 100 at 1 m)."""
        half = 0.5 * size * resolution
        return cls(size, size, resolution, (center[0] - half, center[1] - half))

    @property
    def shape(self) -> tuple:
        return (self.height, self.width)

    @property
    def extent(self) -> tuple:
        """``(x_min, x_max, y_min, y_max)`` in metres, the order ``imshow(extent=...)`` takes."""
        x0, y0 = self.origin
        return (x0, x0 + self.width * self.resolution, y0, y0 + self.height * self.resolution)

    def coarsen(self, factor: int) -> "Grid":
        """The grid with ``factor x factor`` cells merged (same extent)."""
        if self.height % factor or self.width % factor:
            raise ValueError(f"Grid.coarsen: {self.height} x {self.width} is not divisible by {factor}")
        return Grid(self.height // factor, self.width // factor, self.resolution * factor, self.origin)

    def cell_of(self, xy) -> np.ndarray:
        """(M, 2) float metres -> (M, 2) int cells ``(row, col)``; cells may lie outside the grid."""
        xy = np.asarray(xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise ValueError(f"Grid.cell_of: xy must have shape (M, 2), got {xy.shape}")
        if not np.all(np.isfinite(xy)):
            raise ValueError("Grid.cell_of: xy holds NaN or inf")
        col = np.floor((xy[:, 0] - self.origin[0]) / self.resolution).astype(np.int64)
        row = np.floor((xy[:, 1] - self.origin[1]) / self.resolution).astype(np.int64)
        return np.stack([row, col], axis=1)

    def inside(self, cells) -> np.ndarray:
        """(M, 2) int cells -> (M,) bool, True where the cell lies on the grid."""
        cells = np.asarray(cells)
        return ((cells[..., 0] >= 0) & (cells[..., 0] < self.height)
                & (cells[..., 1] >= 0) & (cells[..., 1] < self.width))

    def center_of(self, cells) -> np.ndarray:
        """(..., 2) int cells ``(row, col)`` -> (..., 2) float ``(x, y)`` of the cell centres."""
        cells = np.asarray(cells, dtype=np.float64)
        x = self.origin[0] + (cells[..., 1] + 0.5) * self.resolution
        y = self.origin[1] + (cells[..., 0] + 0.5) * self.resolution
        return np.stack([x, y], axis=-1)

    def cell_centers(self) -> np.ndarray:
        """(H, W, 2) ``(x, y)`` of every cell centre."""
        rows, cols = np.meshgrid(np.arange(self.height), np.arange(self.width), indexing="ij")
        return self.center_of(np.stack([rows, cols], axis=-1))
