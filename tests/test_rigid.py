"""rigid: the Kabsch fit, trimmed ICP and the choice among starts."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from fmatch_cli.geometry.rigid import cube_rotations, icp, kabsch, map_starts, position_starts, register_part, turn_starts

from conftest import icosphere


def _rotation(axis, degrees):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.radians(degrees)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def _lumpy():
    """A closed surface without symmetries: an ellipsoid with a bump."""
    v, f = icosphere(4)
    v = v * np.array([2.0, 1.0, 0.6])
    v[:, 1] += 0.3 * v[:, 0] ** 2 * (v[:, 0] > 0) + 0.2 * v[:, 2] * v[:, 0]
    return v, f


def test_kabsch_recovers_a_motion_and_keeps_it_proper():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(50, 3))
    R0, t0 = _rotation([1, 2, 3], 70), np.array([0.5, -1.0, 2.0])
    R, t = kabsch(X, X @ R0.T + t0)
    np.testing.assert_allclose(R, R0, atol=1e-10)
    np.testing.assert_allclose(t, t0, atol=1e-10)
    # a mirror image is fitted by a rotation, not a reflection
    R, _ = kabsch(X, X * np.array([1.0, 1.0, -1.0]))
    assert np.linalg.det(R) == pytest.approx(1.0)
    # weights: points of weight 0 do not count
    Y = X @ R0.T + t0
    Y[:10] += 5.0
    w = np.r_[np.zeros(10), np.ones(40)]
    R, t = kabsch(X, Y, w)
    np.testing.assert_allclose(R, R0, atol=1e-10)


def test_icp_moves_a_part_back_onto_its_shape():
    """A third of the surface, turned 25 degrees and shifted, is brought back exactly
    (distances ~0) from no motion; a start half a turn away does not get there."""
    v, _ = _lumpy()
    part = v[v[:, 0] > 0.6]
    R0, t0 = _rotation([0.3, 1, 0.2], 25), np.array([0.1, -0.05, 0.08])
    moved = part @ R0.T + t0
    tree = cKDTree(v)
    R, t, dist = icp(moved, tree, np.eye(3), np.zeros(3))
    assert float(np.median(dist)) < 1e-6
    np.testing.assert_allclose(moved @ R.T + t, part, atol=1e-5)
    _, _, far = icp(moved, tree, _rotation([0, 1, 0], 180), np.zeros(3))
    assert float(np.median(far)) > 1e-2


def test_register_part_keeps_the_start_with_the_lower_residual():
    v, _ = _lumpy()
    part = v[v[:, 0] > 0.6]
    R0 = _rotation([0, 1, 0], 180)  # the part in a frame half a turn from the shape's
    moved = part @ R0.T
    # the files' own frame (identity) is wrong; a map that sends most points right is not
    p2p = cKDTree(v).query(part)[1]
    p2p[::5] = 0  # every fifth point sent to one wrong vertex
    starts = map_starts(moved, v, p2p)
    assert set(starts) == {"map", "consensus", "frame"}
    fit = register_part(moved, v, starts)
    assert fit.start in ("map", "consensus")
    assert fit.residual < 1e-3
    np.testing.assert_allclose(fit.apply(moved), part, atol=1e-4)
    np.testing.assert_array_equal(fit.nearest, np.flatnonzero(v[:, 0] > 0.6))  # each point on its own vertex
    # in B's frame already: both starts reach it, the residual in spacings is ~0
    fit = register_part(part, v, map_starts(part, v, p2p))
    assert fit.residual < 1e-3
    assert set(map_starts(part, v, p2p, same_frame=False)) == {"map", "consensus"}


def test_cube_rotations_and_a_part_found_from_a_useless_map():
    """The 24 turns are distinct proper rotations; with them, a part in a random frame is
    registered although the map sends every point to one vertex."""
    turns = cube_rotations()
    assert turns.shape == (24, 3, 3) and len({tuple(np.round(R.ravel())) for R in turns}) == 24
    for R in turns:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
    v, _ = _lumpy()
    part = v[v[:, 0] > 0.6]
    moved = part @ _rotation([1, -2, 0.5], 130).T + np.array([3.0, 1.0, -2.0])
    useless = np.zeros(len(part), dtype=int)
    turns = turn_starts(moved, v, useless)
    assert len(turns) == 2 * 96
    fit = register_part(moved, v, map_starts(moved, v, useless), more=(turns,))
    assert fit.start.startswith("turn")
    assert fit.residual < 1e-3
    np.testing.assert_allclose(fit.apply(moved), part, atol=1e-4)


def test_vertex_spacing_is_the_nearest_neighbour_step():
    from fmatch_cli.geometry.rigid import vertex_spacing

    g = np.stack(np.meshgrid(np.arange(5.0), np.arange(4.0), [0.0]), -1).reshape(-1, 3) * 0.3
    assert vertex_spacing(g) == pytest.approx(0.3)


def test_further_starts_run_only_where_the_first_do_not_place_the_part():
    """`more` is skipped when `starts` already give a residual below `enough`, and its better fit
    wins otherwise."""
    v, _ = _lumpy()
    part = v[v[:, 0] > 0.6]
    good = {"frame": (np.eye(3), np.zeros(3))}
    bad = {"half": (_rotation([0, 1, 0], 180), np.zeros(3))}
    assert register_part(part, v, good, more=(bad,), enough=0.5).start == "frame"
    assert register_part(part, v, bad, more=(good,), enough=0.5).start == "frame"
    assert register_part(part, v, bad, more=(good,), enough=1e9).start == "half"  # good enough: not run


def test_position_starts_put_each_cube_turn_at_places_over_b():
    """24 turns at each of `count` places; each turn is about A's centroid, so A's centroid lands on
    the place; some place lies within A's size of where A's centroid belongs, and the starts alone
    (no map) register the part."""
    v, _ = _lumpy()
    part = v[v[:, 0] > 1.2]  # the far end of B, away from B's centroid
    moved = part @ cube_rotations()[7].T + np.array([3.0, 1.0, -2.0])
    starts = position_starts(moved, v, count=8)
    assert len(starts) == 24 * 8
    c_a = moved.mean(0)
    places = {tuple(np.round(R @ c_a + t, 9)) for R, t in starts.values()}
    assert len(places) == 8
    size = np.sqrt(((part - part.mean(0)) ** 2).sum(1).mean())
    assert min(np.linalg.norm(np.array(p) - part.mean(0)) for p in places) < size
    lo, hi = v.min(0), v.max(0)
    assert all(np.all(np.array(p) >= lo) and np.all(np.array(p) <= hi) for p in places)
    fit = register_part(moved, v, starts, keep=0.5, share=0.4)
    assert fit.residual < 1e-3
    np.testing.assert_allclose(fit.apply(moved), part, atol=1e-4)
