"""``segment.flanks``: where a heap's flank ends (its toe), on analytic height fields."""
from __future__ import annotations

import numpy as np
import pytest

from sitelens.volume.segment import SegmentConfig, flanks


def _field(cell: float, shape):
    """Heights (m) on a 30 m square of ``cell`` cells: ``shape(r)`` of the distance r from its centre."""
    n = int(round(30 / cell))
    c = (np.arange(n) + 0.5) * cell - 15
    X, Y = np.meshgrid(c, c)
    return shape(np.hypot(X, Y))


@pytest.mark.parametrize("cell", [0.1, 0.25, 0.5])
def test_a_cones_flank_reaches_its_toe_on_any_grid(cell):
    """A 1 m × 6 m cone, the object its part above 0.3 m (r < 4.2 m): the flank is the ring out to
    r = 6 m. On cells of 0.25 m and more the ring next to the object was empty, and no flank found."""
    h = _field(cell, lambda r: np.clip(1 - r / 6, 0, None))
    obj = h > 0.3
    f = flanks(obj, h, np.ones_like(obj), cell, SegmentConfig())
    area = f.sum() * cell ** 2
    assert area == pytest.approx(np.pi * (6 ** 2 - 4.2 ** 2), rel=0.25), area
    assert not (f & obj).any()


@pytest.mark.parametrize("cell", [0.1, 0.5])
def test_ground_that_goes_on_falling_is_no_flank(cell):
    """The same object on a slope falling 7 % on every side (a hilltop) out past flank_m: no toe, no flank."""
    h = _field(cell, lambda r: np.where(r < 4.2, 1 - r / 6, 0.3 - 0.07 * (r - 4.2)))
    obj = h > 0.3
    assert not flanks(obj, h, np.ones_like(obj), cell, SegmentConfig()).any()


def test_a_walls_foot_is_no_flank():
    h = _field(0.1, lambda r: np.where(r < 3, 2.0, 0.0))
    obj = h > 0.3
    assert not flanks(obj, h, np.ones_like(obj), 0.1, SegmentConfig()).any()
