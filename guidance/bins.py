"""Bin grids: the disjoint boxes R[p] over which PSG steers the swarm distribution (paper Sec. II).

A :class:`BinGrid` is a rectangular grid of ``rows x cols`` (optionally ``x layers``) axis-aligned
boxes in the world frame (x, y horizontal, z up, metres):

- columns run along +x, rows along +y, layers along +z; ``origin`` is the grid's lower-left
  corner (its smallest x and y);
- the bin index is ``b = (layer * rows + row) * cols + col``, so bin 0 is the lower-left bin of
  the bottom layer (smallest x, y, z);
- ``z_band = (z_lo, z_hi)`` is the vertical extent. A single-layer grid is the usual case: the
  band is the flight band, so every bin is still a 3-D box; with ``layers > 1`` the band is split
  into ``layers`` equal layers.

Boxes are half-open, ``lo <= p < hi`` on every axis, except that the grid's outer upper faces
belong to the last bin on that axis, so the union of the bins is the closed box of the grid
(the paper's compact state space X). A position outside that box, or with a NaN coordinate,
has **no bin**: :meth:`BinGrid.bin_of` returns ``-1`` for it (:data:`OUTSIDE`), and
:meth:`BinGrid.nearest_bin` gives the bin of the closest point of the grid instead.

Distances for eq. (4) are in **bin steps** (:meth:`BinGrid.step_distances`): the Euclidean
distance between the (col, row, layer) indices of two bins, i.e. the distance between their
centres measured in cells. For square cells this is the centre distance divided by the bin side
(neighbours 1, diagonal neighbours sqrt(2)); the ``+ 1`` of eq. (4) is one bin step, so the
farthest bin keeps a small weight. :meth:`BinGrid.centre_distances` gives metres.

The dataclass carries its constraints in field metadata, so a grid can be read from a TOML
table with ``drones.config.from_table(BinGrid, table, source)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["OUTSIDE", "BinGrid"]

OUTSIDE = -1
"""The bin index :meth:`BinGrid.bin_of` returns for a position outside every bin."""


@dataclass(frozen=True)
class BinGrid:
    """A rectangular grid of box bins in the world frame (see the module docstring).

    ``rows`` bins along +y, ``cols`` along +x, ``layers`` along +z; ``cell`` = (size along x,
    size along y) in m; ``origin`` = (x, y) of the lower-left corner in m; ``z_band`` = (z_lo,
    z_hi) in m, the flight band split into ``layers`` layers.
    """

    rows: int = field(metadata={"ge": 1, "le": 10_000, "doc": "bins along +y"})
    cols: int = field(metadata={"ge": 1, "le": 10_000, "doc": "bins along +x"})
    cell: tuple[float, float] = field(
        metadata={"gt": 0.0, "unit": "m", "doc": "bin size along x and y"}
    )
    origin: tuple[float, float] = field(
        default=(0.0, 0.0), metadata={"unit": "m", "doc": "x, y of the lower-left corner"}
    )
    z_band: tuple[float, float] = field(
        default=(0.0, 3.0), metadata={"unit": "m", "doc": "z extent (the flight band)"}
    )
    layers: int = field(default=1, metadata={"ge": 1, "le": 1_000, "doc": "bins along +z"})

    def __post_init__(self) -> None:
        for name in ("rows", "cols", "layers"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        cell = tuple(float(c) for c in self.cell)
        origin = tuple(float(c) for c in self.origin)
        band = tuple(float(c) for c in self.z_band)
        if len(cell) != 2 or not all(np.isfinite(cell)) or min(cell) <= 0.0:
            raise ValueError(f"cell must be two finite sizes > 0 m, got {self.cell!r}")
        if len(origin) != 2 or not all(np.isfinite(origin)):
            raise ValueError(f"origin must be two finite coordinates in m, got {self.origin!r}")
        if len(band) != 2 or not all(np.isfinite(band)) or not band[1] > band[0]:
            raise ValueError(
                f"z_band must be (z_lo, z_hi) with z_hi > z_lo in m, got {self.z_band!r}")
        object.__setattr__(self, "rows", int(self.rows))
        object.__setattr__(self, "cols", int(self.cols))
        object.__setattr__(self, "layers", int(self.layers))
        object.__setattr__(self, "cell", cell)
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "z_band", band)

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def covering(
        cls,
        x_range: tuple[float, float],
        y_range: tuple[float, float],
        rows: int,
        cols: int,
        z_band: tuple[float, float] = (0.0, 3.0),
        layers: int = 1,
    ) -> BinGrid:
        """The grid of ``rows x cols`` equal bins exactly covering ``x_range x y_range`` (m).

        E.g. the four quadrants of a room centred on the origin:
        ``BinGrid.covering((-2, 2), (-2, 2), rows=2, cols=2)`` has its origin at (-2, -2).
        """
        x0, x1 = (float(v) for v in x_range)
        y0, y1 = (float(v) for v in y_range)
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"ranges must be increasing, got x {x_range!r}, y {y_range!r}")
        if isinstance(rows, bool) or isinstance(cols, bool) or int(rows) < 1 or int(cols) < 1:
            raise ValueError(f"rows and cols must be integers >= 1, got {rows!r}, {cols!r}")
        return cls(
            rows=int(rows), cols=int(cols), cell=((x1 - x0) / cols, (y1 - y0) / rows),
            origin=(x0, y0), z_band=z_band, layers=layers,
        )

    @classmethod
    def square(
        cls,
        rows: int,
        cols: int,
        side: float,
        origin: tuple[float, float] = (0.0, 0.0),
        z_band: tuple[float, float] = (0.0, 3.0),
    ) -> BinGrid:
        """A single-layer grid of square bins of ``side`` m (the paper's 5 x 5 of 2.5 m)."""
        return cls(rows=rows, cols=cols, cell=(side, side), origin=origin, z_band=z_band)

    # ------------------------------------------------------------------ geometry
    @property
    def n_bins(self) -> int:
        """Number of bins, ``rows * cols * layers``."""
        return self.rows * self.cols * self.layers

    @property
    def cell_size(self) -> np.ndarray:
        """(3,) bin size along x, y, z in m."""
        dz = (self.z_band[1] - self.z_band[0]) / self.layers
        return np.array([self.cell[0], self.cell[1], dz])

    @property
    def lower(self) -> np.ndarray:
        """(3,) lower corner of the grid, m."""
        return np.array([self.origin[0], self.origin[1], self.z_band[0]])

    @property
    def upper(self) -> np.ndarray:
        """(3,) upper corner of the grid, m."""
        return self.lower + self.cell_size * np.array([self.cols, self.rows, self.layers])

    @property
    def _counts(self) -> np.ndarray:
        return np.array([self.cols, self.rows, self.layers])

    def bin_index(self, row: int | np.ndarray, col: int | np.ndarray,
                  layer: int | np.ndarray = 0) -> int | np.ndarray:
        """Bin index of (row, col, layer); raises ``IndexError`` outside the grid."""
        r, c, l_ = (np.asarray(v) for v in (row, col, layer))
        if np.any((r < 0) | (r >= self.rows) | (c < 0) | (c >= self.cols)
                  | (l_ < 0) | (l_ >= self.layers)):
            raise IndexError(
                f"(row, col, layer) outside a {self.rows}x{self.cols}x{self.layers} grid")
        b = (l_ * self.rows + r) * self.cols + c
        return int(b) if b.ndim == 0 else b

    def indices(self, bins: int | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(row, col, layer) of bin indices (arrays, same shape as ``bins``)."""
        b = self._check_bins(bins)
        col = b % self.cols
        row = (b // self.cols) % self.rows
        layer = b // (self.cols * self.rows)
        return row, col, layer

    def _check_bins(self, bins: int | np.ndarray) -> np.ndarray:
        b = np.asarray(bins)
        if not np.issubdtype(b.dtype, np.integer):
            raise TypeError(f"bin indices must be integers, got dtype {b.dtype}")
        if np.any((b < 0) | (b >= self.n_bins)):
            raise IndexError(f"bin index outside 0..{self.n_bins - 1}")
        return b

    def _ijk(self, bins: int | np.ndarray) -> np.ndarray:
        row, col, layer = self.indices(bins)
        return np.stack([col, row, layer], axis=-1)

    def centres(self) -> np.ndarray:
        """(n_bins, 3) bin centres, m, in bin-index order."""
        ijk = self._ijk(np.arange(self.n_bins))
        return self.lower + (ijk + 0.5) * self.cell_size

    def box(self, b: int) -> tuple[np.ndarray, np.ndarray]:
        """(lo (3,), hi (3,)) corners of bin ``b``, m (a single-layer bin spans the z band)."""
        ijk = self._ijk(int(b))
        lo = self.lower + ijk * self.cell_size
        return lo, lo + self.cell_size

    def boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo (n_bins, 3), hi (n_bins, 3)) corners of every bin, m."""
        lo = self.lower + self._ijk(np.arange(self.n_bins)) * self.cell_size
        return lo, lo + self.cell_size

    def bin_of(self, positions: np.ndarray) -> np.ndarray:
        """(N,) bin index of each of the (N, 3) positions (m); ``-1`` (:data:`OUTSIDE`) for a
        position outside the grid or with a NaN coordinate. A single (3,) position gives (1,)."""
        p = np.atleast_2d(np.asarray(positions, dtype=float))
        if p.shape[-1] != 3 or p.ndim != 2:
            raise ValueError(f"positions must have shape (N, 3), got {np.shape(positions)}")
        rel = (p - self.lower) / self.cell_size
        with np.errstate(invalid="ignore"):
            inside = np.all((rel >= 0.0) & (rel <= self._counts), axis=1)
        ijk = np.zeros(p.shape, dtype=np.int64)
        ijk[inside] = np.minimum(np.floor(rel[inside]).astype(np.int64), self._counts - 1)
        b = (ijk[:, 2] * self.rows + ijk[:, 1]) * self.cols + ijk[:, 0]
        return np.where(inside, b, OUTSIDE)

    def nearest_bin(self, positions: np.ndarray) -> np.ndarray:
        """(N,) bin of the point of the grid closest to each (N, 3) position (m); NaN rows -> -1."""
        p = np.atleast_2d(np.asarray(positions, dtype=float))
        clipped = np.clip(p, self.lower, self.upper)
        return self.bin_of(clipped)

    def random_points(self, bins: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(N, 3) points drawn uniformly inside the given bins, m."""
        ijk = self._ijk(np.asarray(bins))
        u = rng.random(ijk.shape)
        return self.lower + (ijk + u) * self.cell_size

    def step_distances(self) -> np.ndarray:
        """(n_bins, n_bins) distances between bins in **bin steps**, the unit of eq. (4).

        The Euclidean distance between the (col, row, layer) indices of the bins: 1 between side
        neighbours, sqrt(2) between diagonal neighbours, whatever the cell size in metres.
        """
        ijk = self._ijk(np.arange(self.n_bins)).astype(float)
        diff = ijk[:, None, :] - ijk[None, :, :]
        return np.sqrt(np.sum(diff * diff, axis=-1))

    def centre_distances(self) -> np.ndarray:
        """(n_bins, n_bins) distances between bin centres, m."""
        c = self.centres()
        diff = c[:, None, :] - c[None, :, :]
        return np.sqrt(np.sum(diff * diff, axis=-1))
