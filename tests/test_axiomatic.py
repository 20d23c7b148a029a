"""The training-free path (axiomatic.py): the BCICP energy's solver and ZoomOut, on the CC0
example humans, whose files share one vertex order (the ground truth is the identity)."""

import numpy as np
import pytest
import torch

from fmatch_cli.fmaps import axiomatic
from fmatch_cli.fmaps.maps import laplacian_fmap, zoomout
from fmatch_cli.nn.diffusion_net import ShapeOps
from fmatch_cli.settings import DEFAULTS

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def humans(example_spectra):
    return example_spectra


def error(shape_b, p2p_ab):
    """Mean Euclidean distance (unit-area B) from each vertex's image to its true match (itself)."""
    return float(np.linalg.norm(shape_b.vertices[p2p_ab] - shape_b.vertices, axis=1).mean())


def old_path(shape_a, shape_b):
    """The previous baseline: WKS with Laplacian commutativity (closed form) at 30, one-way ZoomOut to 100."""
    oa, ob = ShapeOps.from_shape(shape_a), ShapeOps.from_shape(shape_b)
    C_ba = laplacian_fmap(ob.wks, oa.wks, ob.evals, oa.evals, ob.evecs_trans, oa.evecs_trans, 30)
    return zoomout(C_ba, oa.evecs, ob.evecs, oa.evecs_trans, 100)[0].numpy()


def test_beats_the_old_baseline(humans):
    a, b = humans
    p2p_ab, p2p_ba, C_ba, info = axiomatic.match_shapes(a, b)
    assert p2p_ab.shape == (len(a.vertices),) and p2p_ba.shape == (len(b.vertices),)
    assert C_ba.shape == (200, 200) and info["orientation_term"]
    new, old = error(b, p2p_ab), error(b, old_path(a, b))
    assert new < 0.5 * old, (new, old)
    assert error(a, p2p_ba) < 0.5 * old


def test_sinkhorn_zoomout_refines_the_kept_map(humans):
    """Refining the kept map by Sinkhorn ZoomOut (the default) beats reading the transport plan
    of its C_ba once (rezoom_start None); measured rest -> run01: 0.00178 -> 0.00127."""
    a, b = humans
    once_ab, once_ba, _, info = axiomatic.match_shapes(a, b, rezoom_start=None)
    assert "rezoom_start" not in info
    p2p_ab, p2p_ba, C_ba, info = axiomatic.match_shapes(a, b)
    assert info["rezoom_start"] == DEFAULTS.axiomatic.rezoom_start and C_ba.shape == (200, 200)
    assert error(b, p2p_ab) < 0.85 * error(b, once_ab)
    assert error(a, p2p_ba) < 0.85 * error(a, once_ba)


def mirror_map(shape):
    """The rest pose's left/right self-map (x -> -x), vertex to nearest vertex."""
    from scipy.spatial import cKDTree

    return cKDTree(shape.vertices).query(shape.vertices * np.array([-1.0, 1.0, 1.0]))[1]


def test_the_start_kept_has_the_highest_score(humans):
    a, b = humans
    _, _, _, info = axiomatic.match_shapes(a, b, starts=(20, 30), k_final=60)
    assert [s["k0"] for s in info["starts"]] == [20, 30]
    scores = [s["score"] for s in info["starts"]]
    assert info["k0"] == info["starts"][int(np.argmax(scores))]["k0"]


def test_the_search_stops_at_a_good_enough_start(humans):
    a, b = humans
    kw = dict(starts=(20, 25, 30), k_final=60)
    _, _, _, info = axiomatic.match_shapes(a, b, stop_score=-np.inf, min_starts=2, **kw)
    assert len(info["starts"]) == 2 and info["starts_left"] == 1
    _, _, _, info = axiomatic.match_shapes(a, b, stop_score=None, **kw)
    assert len(info["starts"]) == 3 and info["starts_left"] == 0


def test_start_score_prefers_lower_residuals():
    good = dict(orthogonality=0.2, area=0.1, bijectivity=0.01, orientation=0.01)
    for name in good:
        worse = dict(good, **{name: good[name] * 10})
        assert axiomatic.start_score(worse) < axiomatic.start_score(good), name
    cloud = dict(good, orientation=None)  # a point cloud: the residual is missing, not fatal
    assert np.isfinite(axiomatic.start_score(cloud))


def test_the_confidence_rejects_the_mirrored_map(humans):
    """The residuals see what the descriptors cannot: the left/right mirror of the true map (an
    isometry too) has a confidence far below the true map's."""
    from fmatch_cli.fmaps import confidence

    a, b = humans
    same, mirror = np.arange(len(a.vertices)), mirror_map(a)
    score = lambda p2p: confidence.score(confidence.shape_residuals(a, b, p2p, p2p))
    true, flipped = score(same), score(mirror)
    assert flipped < 0.5 * true, (true, flipped)


def test_orientation_term_is_what_separates_left_from_right(humans):
    """The functional maps of the true map and of the left/right mirrored one: the descriptor
    terms hardly tell them apart (WKS is intrinsic), the orientation term does."""
    a, b = humans
    s_a, s_b = axiomatic.spectral_data(a), axiomatic.spectral_data(b)
    k0 = DEFAULTS.axiomatic.k0
    mirror = mirror_map(a)
    ops = [axiomatic._operators(s, axiomatic.descriptors(s), k0, True) for s in (s_a, s_b)]
    (D_a, X_a, O_a), (D_b, X_b, O_b) = ops
    X_a, X_b = axiomatic._unit(X_a, X_b)
    O_a, O_b = axiomatic._unit(O_a, O_b)

    def terms(p2p_ab):  # C_ba = Phi_a^+ Pi_ab Phi_b
        C = (s_a.evecs[:, :k0] * s_a.mass[:, None]).T @ s_b.evecs[p2p_ab, :k0]
        rel = lambda P, Q: np.linalg.norm(np.matmul(C[None], P) - np.matmul(Q, C[None])) / np.linalg.norm(Q)
        return np.linalg.norm(C @ D_b - D_a) / np.linalg.norm(D_a), rel(X_b, X_a), rel(O_b, O_a)

    true, flipped = terms(np.arange(len(a.vertices))), terms(mirror)
    assert flipped[0] < 2 * true[0] and flipped[1] < 2 * true[1]   # descriptors: about alike
    assert flipped[2] > 2 * true[2]                                 # orientation: far apart


def test_resolvent_mask_is_bounded_and_vanishes_on_equal_eigenvalues():
    ev = np.array([0.0, 1.0, 2.5, 40.0, 900.0])
    res, sq = axiomatic.laplacian_mask(ev, ev, "resolvent"), axiomatic.laplacian_mask(ev, ev, "squared")
    assert np.allclose(np.diag(res), 0) and np.allclose(np.diag(sq), 0)
    assert np.isclose(np.linalg.norm(res), 1) and np.isclose(np.linalg.norm(sq), 1)
    # the squared mask is all in its far corner; the resolvent one spreads over the low spectrum too
    assert sq[0, 1] / sq.max() < 1e-5 < res[0, 1] / res.max()
    with pytest.raises(ValueError):
        axiomatic.laplacian_mask(ev, ev, "cubic")


def test_starts_are_specs_and_reported(humans):
    """match_shapes takes Start specs (descriptors, weights, size) and lists each in info."""
    a, b = humans
    cfg = DEFAULTS.axiomatic
    wide = axiomatic.Start(20, n_eig=cfg.wide_eigenpairs, step=cfg.wide_step, weights=tuple(cfg.wide_weights))
    _, _, _, info = axiomatic.match_shapes(a, b, starts=(axiomatic.Start(20), wide), k_final=60)
    assert [s["wks_eigenpairs"] for s in info["starts"]] == [cfg.wks_eigenpairs, 128]
    assert info["starts"][1]["weights"] == list(cfg.wide_weights)
    assert info["start"] == int(np.argmax([s["score"] for s in info["starts"]]))


@pytest.mark.parametrize("mask", ["squared", "resolvent"])
def test_gradient_matches_finite_differences(humans, mask):
    a, b = humans
    s_a, s_b = axiomatic.spectral_data(a), axiomatic.spectral_data(b)
    k0 = 8
    parts = []
    for s in (s_a, s_b):
        d = axiomatic.descriptors(s)
        parts.append(axiomatic._operators(s, d, k0, True))
    (D_a, X_a, O_a), (D_b, X_b, O_b) = parts
    f = axiomatic.energy_terms(k0, D_a, D_b, X_a, X_b, O_a, O_b, s_a.evals, s_b.evals, (1.0, 0.1, 0.5, 0.5), mask)
    c = np.random.default_rng(0).normal(size=k0 * k0)
    E, g = f(c)
    d = np.random.default_rng(1).normal(size=k0 * k0)
    h = 1e-6
    fd = (f(c + h * d)[0] - f(c - h * d)[0]) / (2 * h)
    assert abs(fd - g @ d) < 1e-5 * max(1.0, abs(fd))


def test_point_cloud_falls_back_without_orientation(humans):
    a, b = humans
    import dataclasses

    cloud = dataclasses.replace(b, faces=np.zeros((0, 3), dtype=np.int64))
    p2p_ab, _, _, info = axiomatic.match_shapes(a, cloud, k_final=60)
    assert not info["orientation_term"]
    assert p2p_ab.shape == (len(a.vertices),)
