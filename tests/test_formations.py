"""guidance.formations: formations from ASCII masks (files in data/formations/) and weights."""

from __future__ import annotations

import numpy as np
import pytest

from guidance.bins import BinGrid
from guidance.formations import (
    FormationError,
    formation_from_weights,
    load_formation,
    parse_mask,
    uniform_formation,
)

GRID = BinGrid.square(5, 5, 2.5)


def test_the_papers_i():
    pi = load_formation("i_5x5", GRID)
    assert pi.shape == (25,)
    assert np.count_nonzero(pi) == 13
    np.testing.assert_allclose(pi[pi > 0], 1.0 / 13.0)
    assert pi.sum() == pytest.approx(1.0, abs=1e-15)
    on = {(int(r), int(c)) for r, c in zip(*GRID.indices(np.flatnonzero(pi))[:2])}
    top = {(4, c) for c in range(5)}
    bottom = {(0, c) for c in range(5)}
    middle = {(r, 2) for r in range(5)}
    assert on == top | bottom | middle


def test_quadrants():
    g = BinGrid.covering((-2.0, 2.0), (-2.0, 2.0), rows=2, cols=2)
    np.testing.assert_allclose(load_formation("quadrants_2x2", g), np.full(4, 0.25))
    np.testing.assert_allclose(uniform_formation(g), np.full(4, 0.25))


def test_first_line_is_largest_y_and_weights():
    g = BinGrid.square(2, 3, 1.0)
    pi = parse_mask("# comment\n3 . .   # top row\n\nX . 0\n", g)
    # bottom row (row 0) = "X . 0": bin 0 weight 1; top row (row 1) = "3 . .": bin 3 weight 3
    np.testing.assert_allclose(pi, [0.25, 0, 0, 0.75, 0, 0])


def test_layered_mask():
    g = BinGrid(rows=1, cols=2, cell=(1.0, 1.0), layers=2)
    pi = parse_mask("X.\n---\n.X\n", g)
    np.testing.assert_allclose(pi, [0.5, 0.0, 0.0, 0.5])
    with pytest.raises(FormationError, match=r"m.txt:1: the mask has 1 layer\(s\), the grid has 2"):
        parse_mask("XX\n", g, source="m.txt")


@pytest.mark.parametrize("text, line, words", [
    ("XXXXX\nXXXX\nXXXXX\nXXXXX\nXXXXX\n", 2,
     "wrong size: the row has 4 bins, the grid has 5 columns"),
    ("XXXXX\nXXXXX\nXXXXX\nXXXXX\n", 4, "wrong size: layer 0 of the mask has 4 rows"),
    ("XXXXX\n" * 5 + "# extra\nXXXXX\n", 7, "wrong size: layer 0 of the mask has 6 rows"),
    ("# header\n.....\n.....\n..?..\n.....\n.....\n", 4, "unknown character '?'"),
    ("# header\n.....\n.....\n.....\n0000.\n.....\n", 2, "no bin set"),
])
def test_bad_masks_name_file_and_line(text, line, words):
    with pytest.raises(FormationError) as info:
        parse_mask(text, GRID, source="data/formations/bad.txt")
    err = info.value
    assert err.source == "data/formations/bad.txt"
    assert err.line == line
    assert str(err).startswith(f"data/formations/bad.txt:{line}: ")
    assert words in str(err)


def test_bad_mask_file_names_the_path(tmp_path):
    path = tmp_path / "broken.txt"
    path.write_text("X X X X X\nX X X X X\nX X Q X X\nX X X X X\nX X X X X\n")
    with pytest.raises(FormationError, match=rf"^{path}:3: unknown character 'Q'"):
        load_formation(path, GRID)
    with pytest.raises(FormationError, match="not found"):
        load_formation(tmp_path / "missing.txt", GRID)
    with pytest.raises(FormationError, match="mask is empty"):
        parse_mask("# nothing\n\n", GRID)


def test_mask_of_the_wrong_grid():
    with pytest.raises(FormationError, match="wrong size"):
        load_formation("i_5x5", BinGrid.square(2, 2, 1.0))


def test_from_weights():
    pi = formation_from_weights(np.arange(25, dtype=float), GRID)
    assert pi.sum() == pytest.approx(1.0)
    assert pi[24] == pytest.approx(24.0 / 300.0)
    with pytest.raises(FormationError, match="expected 25 weights"):
        formation_from_weights(np.ones(24), GRID)
    with pytest.raises(FormationError, match=">= 0"):
        formation_from_weights(np.r_[-1.0, np.ones(24)], GRID)
    with pytest.raises(FormationError, match="no bin set"):
        formation_from_weights(np.zeros(25), GRID)
    with pytest.raises(FormationError, match="finite"):
        formation_from_weights(np.r_[np.nan, np.ones(24)], GRID)
