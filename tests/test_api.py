"""The Python API (fmatch_cli.match, Matcher, Settings, load_model) on paths, trimesh meshes,
(vertices, faces) arrays and point clouds; the CLI runs the same pipeline."""
import os

import numpy as np
import pytest
import trimesh

import fmatch_cli
from conftest import run_cli
from fmatch_cli.errors import InputError, UsageError
from fmatch_cli.io.mesh import load_mesh


@pytest.fixture(scope="module")
def tiny(env):
    """A Matcher of the tiny test model (k = 30), no TTA, and two sphere paths."""
    return fmatch_cli.Matcher(env["model"], tta=0, device="cpu", cache_dir=env["cache"]), env["a"], env["b"]


def test_paths_trimesh_and_arrays_give_the_same_map(tiny):
    matcher, a, b = tiny
    by_path = matcher.match(a, b)
    ma, mb = load_mesh(a), load_mesh(b)
    as_trimesh = matcher.match(trimesh.Trimesh(ma.vertices, ma.faces, process=False),
                               trimesh.Trimesh(mb.vertices, mb.faces, process=False))
    as_arrays = matcher.match((ma.vertices, ma.faces), (mb.vertices, mb.faces))
    assert by_path.p2p_ab.shape == (ma.n_original,) and by_path.p2p_ab.dtype == np.int64
    np.testing.assert_array_equal(by_path.p2p_ab, as_trimesh.p2p_ab)
    np.testing.assert_array_equal(by_path.p2p_ab, as_arrays.p2p_ab)
    assert 0.0 <= by_path.confidence <= 1.0 and by_path.info["confidence"] == by_path.confidence
    assert by_path.C_ba.shape == (30, 30) and by_path.coverage is None  # p2p_ba: where the refinement made it
    assert set(by_path.seconds) >= {"load", "choose_model", "network_map", "confidence", "total"}


def test_both_directions_and_a_point_cloud(tiny):
    matcher, a, b = tiny
    mb = load_mesh(b)
    res = matcher.match(a, b, both=True, coverage=True)
    assert res.p2p_ba.shape == (mb.n_original,) and res.coverage.shape == (mb.n_original,)
    cloud = matcher.match(load_mesh(a).vertices, b)  # vertices alone: a point cloud
    assert cloud.p2p_ab.shape == (load_mesh(a).n_original,) and cloud.info["vertices_a"] == 642


def test_match_function_and_settings(env):
    """fmatch_cli.match with Settings: refine.start=0 gives the feature nearest neighbours
    (reported), and matches what the CLI writes with --set refine.start=0."""
    settings = fmatch_cli.Settings().replace(**{"refine.start": 0})
    res = fmatch_cli.match(env["a"], env["b"], model=env["model"], tta=0, settings=settings, device="cpu",
                           cache_dir=env["cache"])
    assert res.info["refine"] == 0
    out = f"{env['tmp']}/api_cli.txt"
    code, _, err = run_cli("match", env["a"], env["b"], "-o", out, "--model", env["model"], "--tta", "0",
                           "--set", "refine.start=0", "--cache-dir", env["cache"], "--quiet")
    assert code == 0, err
    np.testing.assert_array_equal(np.loadtxt(out, dtype=np.int64), res.p2p_ab)


def test_bad_inputs_are_input_errors(tiny):
    matcher, a, _ = tiny
    with pytest.raises(InputError, match="NaN"):
        v = load_mesh(a).vertices.copy()
        v[3] = np.nan
        matcher.match((v, load_mesh(a).faces), a)
    with pytest.raises(InputError, match="faces"):
        matcher.match((load_mesh(a).vertices, np.zeros((4, 4), dtype=np.int64)), a)
    with pytest.raises(InputError, match="expected a path"):
        matcher.match(object(), a)
    with pytest.raises(UsageError, match="unknown setting"):
        fmatch_cli.Settings().replace(**{"refine.bogus": 1})


def test_load_model_returns_a_model_and_its_config():
    model, cfg = fmatch_cli.load_model("faust")
    assert int(cfg["k"]) > 0 and hasattr(model, "features")


def test_a_shape_wound_inward_gets_the_same_map():
    """Faces in the other order (normals into the body) would mirror the network's gradient
    features, and the map would come out left/right flipped at full confidence; the shape is
    wound outward first (geometry.orientation), with a warning."""
    import warnings

    from conftest import EXAMPLES

    a, b = os.path.join(EXAMPLES, "human_rest_3k.obj"), os.path.join(EXAMPLES, "human_run01_3k.obj")
    matcher = fmatch_cli.Matcher("faust", tta=0, device="cpu")
    ma = load_mesh(a)
    res = matcher.match(a, b)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        turned = matcher.match((ma.vertices, ma.faces[:, ::-1]), b)
    assert any("wound inward" in str(w.message) for w in caught)
    assert np.mean(turned.p2p_ab == res.p2p_ab) > 0.95
