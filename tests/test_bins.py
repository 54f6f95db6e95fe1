"""guidance.bins: bin of a position, centres, boxes, distances in bin steps, grid construction."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drones.config import ConfigError, from_table
from guidance.bins import OUTSIDE, BinGrid


@pytest.fixture
def paper_grid() -> BinGrid:
    """The paper's Section IV grid: 5 x 5 bins of 2.5 m."""
    return BinGrid.square(5, 5, 2.5, z_band=(0.0, 2.0))


def test_numbering_and_centres(paper_grid):
    g = paper_grid
    assert g.n_bins == 25
    c = g.centres()
    assert c.shape == (25, 3)
    np.testing.assert_allclose(c[0], [1.25, 1.25, 1.0])          # lower-left bin, band centre
    np.testing.assert_allclose(c[4], [11.25, 1.25, 1.0])         # along +x first
    np.testing.assert_allclose(c[5], [1.25, 3.75, 1.0])          # then +y
    np.testing.assert_allclose(c[24], [11.25, 11.25, 1.0])
    assert g.bin_index(4, 2) == 22
    row, col, layer = g.indices(np.array([0, 7, 24]))
    assert row.tolist() == [0, 1, 4] and col.tolist() == [0, 2, 4] and layer.tolist() == [0, 0, 0]
    np.testing.assert_array_equal(g.bin_of(c), np.arange(25))


def test_box_is_3d_with_the_flight_band(paper_grid):
    lo, hi = paper_grid.box(7)
    np.testing.assert_allclose(lo, [5.0, 2.5, 0.0])
    np.testing.assert_allclose(hi, [7.5, 5.0, 2.0])
    los, his = paper_grid.boxes()
    np.testing.assert_allclose(los[7], lo)
    np.testing.assert_allclose(his[7], hi)


def test_outside_and_boundaries(paper_grid):
    g = paper_grid
    pts = np.array([
        [-0.01, 1.0, 1.0],      # left of the grid
        [1.0, 12.51, 1.0],      # beyond the top
        [1.0, 1.0, 2.01],       # above the flight band
        [1.0, 1.0, -0.01],      # below it
        [np.nan, 1.0, 1.0],     # no measurement
        [2.5, 2.5, 1.0],        # shared corner of bins 0, 1, 5, 6: half-open -> bin 6
        [12.5, 12.5, 2.0],      # the grid's outer upper corner belongs to the last bin
        [0.0, 0.0, 0.0],        # the grid's lower corner
    ])
    assert g.bin_of(pts).tolist() == [OUTSIDE] * 5 + [6, 24, 0]
    assert g.bin_of(np.array([1.0, 1.0, 1.0])).tolist() == [0]
    assert g.nearest_bin(pts[:4]).tolist() == [0, 20, 0, 0]
    with pytest.raises(ValueError):
        g.bin_of(np.zeros((3, 2)))


@settings(max_examples=200, deadline=None)
@given(st.floats(-5, 20), st.floats(-5, 20), st.floats(-1, 3))
def test_bin_of_agrees_with_boxes(x, y, z):
    g = BinGrid.covering((-2.0, 13.0), (1.0, 9.0), rows=3, cols=4, z_band=(0.5, 2.5))
    b = int(g.bin_of(np.array([[x, y, z]]))[0])
    los, his = g.boxes()
    in_box = np.all((los <= [x, y, z]) & ([x, y, z] <= his), axis=1)
    if b == OUTSIDE:
        assert not in_box.any()
    else:
        assert in_box[b]


def test_step_distances_are_in_bin_steps(paper_grid):
    d = paper_grid.step_distances()
    assert d.shape == (25, 25)
    np.testing.assert_allclose(d, d.T)
    assert np.all(np.diag(d) == 0.0)
    assert d[0, 1] == pytest.approx(1.0)
    assert d[0, 6] == pytest.approx(np.sqrt(2.0))
    assert d[0, 24] == pytest.approx(4.0 * np.sqrt(2.0))
    # Same grid in metres: the step distance is the centre distance divided by the bin side.
    np.testing.assert_allclose(paper_grid.centre_distances() / 2.5, d, atol=1e-12)
    # Independent of the cell size in metres.
    np.testing.assert_allclose(BinGrid.square(5, 5, 0.4).step_distances(), d)


def test_quadrants_of_a_room_around_the_origin():
    g = BinGrid.covering((-2.0, 2.0), (-2.0, 2.0), rows=2, cols=2, z_band=(0.3, 2.0))
    assert g.origin == (-2.0, -2.0)
    assert g.cell == (2.0, 2.0)
    pts = np.array([[-1, -1, 1], [1, -1, 1], [-1, 1, 1], [1, 1, 1]], dtype=float)
    assert g.bin_of(pts).tolist() == [0, 1, 2, 3]
    lo, hi = g.box(3)
    np.testing.assert_allclose(lo, [0.0, 0.0, 0.3])
    np.testing.assert_allclose(hi, [2.0, 2.0, 2.0])


def test_layers():
    g = BinGrid(rows=2, cols=3, cell=(1.0, 1.0), z_band=(0.0, 3.0), layers=3)
    assert g.n_bins == 18
    np.testing.assert_allclose(g.cell_size, [1.0, 1.0, 1.0])
    assert g.bin_of(np.array([[2.5, 1.5, 2.5]])).tolist() == [17]
    assert g.step_distances()[0, 17] == pytest.approx(np.sqrt(4 + 1 + 4))


def test_random_points_lie_in_their_bins(paper_grid):
    rng = np.random.default_rng(3)
    bins = rng.integers(0, 25, 500)
    pts = paper_grid.random_points(bins, rng)
    np.testing.assert_array_equal(paper_grid.bin_of(pts), bins)


@pytest.mark.parametrize("kwargs, word", [
    ({"rows": 0, "cols": 5, "cell": (1.0, 1.0)}, "rows"),
    ({"rows": 5, "cols": 5, "cell": (1.0, -1.0)}, "cell"),
    ({"rows": 5, "cols": 5, "cell": (1.0, 1.0), "z_band": (2.0, 1.0)}, "z_band"),
    ({"rows": 5, "cols": 5, "cell": (1.0, 1.0), "origin": (np.inf, 0.0)}, "origin"),
])
def test_invalid_grids_raise(kwargs, word):
    with pytest.raises(ValueError, match=word):
        BinGrid(**kwargs)


def test_bad_bin_index_raises(paper_grid):
    with pytest.raises(IndexError):
        paper_grid.box(25)
    with pytest.raises(IndexError):
        paper_grid.bin_index(5, 0)


def test_grid_from_a_toml_table():
    g = from_table(BinGrid, {"rows": 5, "cols": 5, "cell": [2.5, 2.5]}, "room.toml", "grid")
    assert g == BinGrid.square(5, 5, 2.5)
    with pytest.raises(ConfigError, match=r"room.toml: grid.cell\[1\].*> 0"):
        from_table(BinGrid, {"rows": 5, "cols": 5, "cell": [2.5, 0.0]}, "room.toml", "grid")
    with pytest.raises(ConfigError, match=r"grid.rows"):
        from_table(BinGrid, {"rows": 0, "cols": 5, "cell": [2.5, 2.5]}, "room.toml", "grid")
