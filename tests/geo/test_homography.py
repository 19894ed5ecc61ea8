import numpy as np
import pytest

from sitelens.errors import InputError
from sitelens.geo.homography import (H_drawingpx_from_drawing, apply_homography, compose, drawing_to_pixel,
                                     fit_homography, is_degenerate, pixel_to_drawing, polygon_is_convex)

H_TRUE = np.array([[0.012, 0.0015, 2.0], [-0.0008, -0.011, 9.0], [2e-6, -4e-6, 1.0]])


def grid(n=5, w=1280, h=720):
    u, v = np.meshgrid(np.linspace(0, w, n), np.linspace(0, h, n))
    return np.column_stack([u.ravel(), v.ravel()])


def test_fit_recovers_exact_homography():
    src = grid()
    fit = fit_homography(src, apply_homography(H_TRUE, src))
    np.testing.assert_allclose(apply_homography(fit.H, grid(9)), apply_homography(H_TRUE, grid(9)), atol=1e-6)
    assert fit.residuals.max() < 1e-6


def test_chain_matches_composition():
    H_ref_from_frame = np.array([[0.9, 0.05, 30], [-0.02, 1.1, -12], [1e-5, 2e-5, 1]])
    chained = compose(H_TRUE, H_ref_from_frame)
    pts = grid()
    np.testing.assert_allclose(apply_homography(chained, pts),
                               apply_homography(H_TRUE, apply_homography(H_ref_from_frame, pts)), atol=1e-9)
    assert chained[2, 2] == pytest.approx(1.0)


def test_drawing_pixel_convention_bottom_left_origin():
    S, h = 50.0, 700
    assert pixel_to_drawing(np.array([[0, h]]), S, h).tolist() == [[0.0, 0.0]]
    assert pixel_to_drawing(np.array([[100, 0]]), S, h).tolist() == [[2.0, 14.0]]
    m = np.array([[1.5, 3.25], [10, 0.5]])
    np.testing.assert_allclose(pixel_to_drawing(drawing_to_pixel(m, S, h), S, h), m)
    np.testing.assert_allclose(apply_homography(H_drawingpx_from_drawing(S, h), m), drawing_to_pixel(m, S, h))


@pytest.mark.parametrize("src,msg", [
    (np.array([[0, 0], [1, 0], [0, 1.0]]), "at least 4"),
    (np.array([[0, 0], [1, 1], [2, 2], [3, 3.0]]), "collinear"),
    (np.array([[0, 0], [1, 0], [0, 1], [np.nan, 1.0]]), "NaN"),
])
def test_bad_pairs_are_refused(src, msg):
    with pytest.raises(InputError, match=msg):
        fit_homography(src, src * 2)


def test_inconsistent_pairs_name_the_worst_pair():
    src = grid(3)
    dst = apply_homography(H_TRUE, src)
    dst[4] += [1.0, -2.0]     # a mistyped drawing coordinate
    with pytest.raises(InputError, match="pair 4"):
        fit_homography(src, dst, max_residual=0.25)


def test_degeneracy_and_convexity():
    assert is_degenerate(np.array([[0, 0], [1, 1e-6], [2, 0], [3, 1e-6]]))
    assert not is_degenerate(grid(2))
    assert polygon_is_convex(np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]]))
    assert not polygon_is_convex(np.array([[0, 0], [1, 1], [1, 0], [0, 1.0]]))  # bow-tie


def test_all_but_one_point_on_a_line_is_degenerate():
    """Five clicks along a ground line and one on a roof: 7 constraints for 8 unknowns. The fit
    had no residual and put the drawing's points metres off; now refused."""
    line = np.column_stack([np.linspace(100, 1200, 5), np.full(5, 650.0)])
    src = np.vstack([line, [[640, 80]]])
    assert is_degenerate(src) and is_degenerate(src[[0, 2, 4, 5]])      # 4 points, 3 on a line
    with pytest.raises(InputError, match="all but one on a line"):
        fit_homography(src, apply_homography(H_TRUE, src), max_residual=0.25)
    two_off = np.vstack([src, [[300, 300]]])                             # two off the line: determined
    assert not is_degenerate(two_off)
    fit = fit_homography(two_off, apply_homography(H_TRUE, two_off))
    np.testing.assert_allclose(apply_homography(fit.H, grid(4)), apply_homography(H_TRUE, grid(4)), atol=1e-4)



def test_points_given_twice_count_once():
    """Three clicks each entered twice (a pairs file merged twice): 6 pairs, 6 constraints for 8
    unknowns, an exact fit metres off; 4 points with 3 on a line, each twice, passed too."""
    tri = np.repeat([[100.0, 100.0], [900.0, 120.0], [500.0, 650.0]], 2, axis=0)
    assert is_degenerate(tri)
    with pytest.raises(InputError, match="collinear or coincident"):
        fit_homography(tri, apply_homography(H_TRUE, tri))
    line3 = np.repeat([[100.0, 650.0], [600.0, 650.0], [1100.0, 650.0], [640.0, 80.0]], 2, axis=0)
    assert is_degenerate(line3)
    four = np.repeat(grid(2), 2, axis=0)                              # the 4 corners, each twice
    assert not is_degenerate(four) and not is_degenerate(grid(2))   # 4 distinct in general position stay good


def test_drawing_quad_problem_tells_views_from_non_views():
    """One small marker fits any homography exactly: a frame whose horizon crosses it (7 m off,
    reported ok by the fiducial method), a mirrored one (a reference with drawing y measured
    down), a bow-tie; a camera's view of the plane is none of these."""
    from sitelens.geo.homography import drawing_quad_problem

    view = np.array([[0.01, 0.0, 1.0], [0.0, -0.01, 8.0], [0.0, 0.0, 1.0]])     # 1 cm a pixel, v down → y up
    assert drawing_quad_problem(view, 640, 360) is None
    tilted = view.copy()
    tilted[2] = [0.0, 4e-4, 1.0]                                            # perspective, horizon above the frame
    assert drawing_quad_problem(tilted, 640, 360) is None
    mirrored = np.diag([1.0, -1.0, 1.0]) @ view
    assert "mirrored" in drawing_quad_problem(mirrored, 640, 360)
    horizon = view.copy()
    horizon[2] = [0.0, -1 / 180.0, 1.0]                                     # w = 0 on the frame's middle row
    assert "horizon" in drawing_quad_problem(horizon, 640, 360)
    assert "not finite" in drawing_quad_problem(np.full((3, 3), np.nan), 640, 360)


@pytest.mark.parametrize("offset", [0.0, 1e4, 5e5, 5e6])
def test_exact_pairs_fit_exactly_wherever_the_coordinates_lie(offset):
    """Drawing metres in a national grid (millions of metres): exact pairs came out 0.15 m off
    at 5e6 m, and a max_residual of a few cm refused good pairs."""
    from sitelens.geo.homography import apply_homography, fit_homography

    H = np.array([[0.02, 0.001, 3.0], [-0.0005, 0.021, 7.0], [1e-6, 2e-6, 1.0]])
    src = np.array([[10.0, 20.0], [600.0, 40.0], [620.0, 430.0], [30.0, 450.0], [300.0, 240.0], [150.0, 100.0]])
    dst = apply_homography(H, src) + offset
    fit = fit_homography(src, dst, max_residual=0.001)
    assert fit.residuals.max() < 1e-6 * max(1.0, offset / 1e4)
