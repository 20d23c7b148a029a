"""Confidence of a map (confidence.py): the true map of the CC0 example humans (one vertex order:
the identity) against broken ones: a random permutation and the left/right mirrored map."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from fmatch_cli.fmaps import confidence


@pytest.fixture(scope="module")
def humans(example_spectra):
    return example_spectra


def mirror_map(shape):
    """The rest pose's left/right self-map: each vertex to the vertex nearest its mirror image."""
    v = shape.vertices
    return cKDTree(v).query(v * np.array([-1.0, 1.0, 1.0]))[1]


def residuals(a, b, p2p_ab, p2p_ba):
    return confidence.residuals(a.vertices, a.faces, a.mass, a.evecs, b.vertices, b.faces, b.mass, b.evecs,
                                p2p_ab, p2p_ba)


def test_true_map_scores_above_broken_ones(humans):
    a, b = humans
    n = len(a.vertices)
    ident = np.arange(n)
    flip = mirror_map(a)                       # vertex i of rest -> the mirror of i on run (same order)
    rand = np.random.default_rng(0).permutation(n)
    good = residuals(a, b, ident, ident)
    flipped = residuals(a, b, flip, flip)      # the mirror is its own inverse
    random = residuals(a, b, rand, np.argsort(rand))
    # the mirrored map is near-isometric: only the orientation residual sees it
    assert flipped["orientation"] > 10 * good["orientation"] and flipped["orientation"] > 0.5
    for name in ("orthogonality", "area"):
        assert random[name] > 2 * good[name], name
    s_good, s_flip, s_rand = (confidence.score(r) for r in (good, flipped, random))
    assert s_good > confidence.LOW_CONFIDENCE > max(s_flip, s_rand), (s_good, s_flip, s_rand)


def test_missing_residuals_are_tolerated(humans):
    a, b = humans
    r = residuals(a, b, np.arange(len(a.vertices)), None)
    assert r["bijectivity"] is None
    cloud = confidence.residuals(a.vertices, np.zeros((0, 3), int), a.mass, a.evecs, b.vertices,
                                 np.zeros((0, 3), int), b.mass, b.evecs, np.arange(len(a.vertices)))
    assert cloud["orientation"] is None
    assert 0.0 <= confidence.score(cloud) <= 1.0


def test_the_model_offset_applies_to_its_model_only():
    res = dict(orthogonality=0.3, area=0.3, bijectivity=0.01, orientation=0.03)
    plain, animal = confidence.score(res), confidence.score(res, model="smal")
    assert animal > plain  # the animal model's good maps have larger residuals
    assert confidence.score(res, model="my_checkpoint") == plain == confidence.score(res, model="faust")
    assert confidence.score(res, model="smal", offsets={}) == plain


@pytest.fixture(scope="module")
def part_of_run(humans, tmp_path_factory):
    """A plane cut of the example human run01 (60-75% of its area) as a SpectralShape, the true
    map from its vertices to rest's (the identity restricted) and its area ratio."""
    from fmatch_cli.spectral.preprocess import load_shape
    from fmatch_cli.train.partial_shapes import plane_cut

    run = humans[1]
    verts = run.vertices / run.scale + run.centre  # the file's coordinates, in rest's units
    kept, faces = plane_cut(verts, run.faces, np.random.default_rng(3), keep=(0.6, 0.75))
    mesh, part, _ = load_shape((verts[kept], faces), 200, str(tmp_path_factory.mktemp("part")))
    tri = lambda v, f: 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()
    return part, kept[mesh.kept], tri(verts[kept], faces) / tri(verts, run.faces)


def test_partial_confidence_tells_a_part_map_from_broken_ones(humans, part_of_run):
    from fmatch_cli.matching.partial import map_distortions

    rest = humans[0]
    part, true_map, ratio = part_of_run
    flipped = mirror_map(rest)[true_map]
    random = np.random.default_rng(0).integers(len(rest.vertices), size=len(true_map))
    res = {}
    for name, p2p in (("true", true_map), ("flipped", flipped), ("random", random)):
        distortion = map_distortions(part, rest, [p2p], partial=True)[0]
        res[name] = confidence.partial_residuals(part, rest, p2p, ratio, distortion)
    assert res["random"]["slanted"] > 1.5 * res["true"]["slanted"]
    assert res["random"]["excess"] > 1.5 * res["true"]["excess"]
    assert res["flipped"]["orientation"] > 0.5 > 10 * res["true"]["orientation"]
    s = {name: confidence.partial_score(r) for name, r in res.items()}
    assert s["true"] > confidence.LOW_CONFIDENCE > max(s["flipped"], s["random"]), s
    missing = confidence.partial_score(dict(res["true"], distortion=None))
    assert 0.0 <= missing <= 1.0
