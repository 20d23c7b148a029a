"""model_choice: the shipped model whose training spectra are nearest (whole shapes), or whose
unsupervised loss on the pair is lowest (a partial A)."""
import os

import numpy as np
import pytest
import torch

from fmatch_cli.nn.checkpoint import PARTIAL_MODELS, installed_models, load_model
from fmatch_cli.matching import Matcher
from fmatch_cli.settings import DEFAULTS
from fmatch_cli.errors import FmatchError
from fmatch_cli.matching.model_choice import choose_model, pair_losses, reference_evals, signature, spectral_distances
from fmatch_cli.nn.diffusion_net import ShapeOps
from fmatch_cli.nn.model import FMatchModel
from fmatch_cli.spectral.preprocess import load_shape
from fmatch_cli.train.trainer import Trainer

from conftest import EXAMPLES
from test_train import SMALL, small_cfg, write_spheres

torch.set_num_threads(1)


def test_the_trained_model_wins_on_its_shapes(tmp_path):
    files = write_spheres(str(tmp_path))
    cache = str(tmp_path / "cache")
    Trainer(files, small_cfg(40), str(tmp_path / "m.pt"), cache_dir=cache, log=lambda *a: None).run()
    trained, _ = load_model(str(tmp_path / "m.pt"))
    torch.manual_seed(0)
    untrained = FMatchModel(**trained.config).eval()
    ops = [ShapeOps.from_shape(load_shape(f, 30, cache)[1], "cpu") for f in files[:2]]
    losses = pair_losses({"untrained": untrained, "trained": trained}, *ops)
    assert losses["trained"] < losses["untrained"]
    assert choose_model({"untrained": untrained, "trained": trained}, *ops)[0] == "trained"
    assert pair_losses({"trained": trained}, *ops) == {"trained": losses["trained"]}  # one fixed sample


def test_auto_picks_the_human_model_for_people(tmp_path):
    if len(set(installed_models()) - set(PARTIAL_MODELS)) < 2:
        import pytest

        pytest.skip("needs both shipped models")
    a, b = (os.path.join(EXAMPLES, f"human_{n}_3k.obj") for n in ("rest", "run01"))
    res = Matcher("auto", tta=0, cache_dir=str(tmp_path / "cache")).match(a, b)
    assert res.info["model"] == "faust"
    assert set(res.info["model_distances"]) == set(installed_models()) - set(PARTIAL_MODELS)  # no partial model
    assert res.info["model_distances"]["faust"] < res.info["model_distances"]["smal"]
    assert Matcher("smal", tta=0, cache_dir=str(tmp_path / "cache")).match(a, b).info["model"] == "smal"


@pytest.mark.slow  # over 10 s: `pytest -m 'not slow'` skips it
def test_auto_matches_a_partial_a_with_a_partial_model(tmp_path, monkeypatch):
    """With shipped partial-shape models installed, `--model auto` chooses among them for a
    partial A (by B's spectrum; by the pair loss without model_choice.partial_by_template) and
    among the full-shape models otherwise; a named model is used as it is."""
    import trimesh

    from fmatch_cli.nn import checkpoint
    from fmatch_cli.nn.checkpoint import save_checkpoint

    monkeypatch.setattr(checkpoint, "SHIPPED_DIR", str(tmp_path))
    for i, name in enumerate(("faust", "smal", "faust_partial", "smal_partial")):
        torch.manual_seed(i)
        model = FMatchModel(input_type="xyz", rotation="canonical", width=16, n_blocks=1, c_out=16, k_eig=16)
        save_checkpoint(str(tmp_path / checkpoint.SHIPPED[name]), model, 30)
    assert installed_models() == ["faust", "smal", "faust_partial", "smal_partial"]
    full = os.path.join(EXAMPLES, "human_rest_3k.obj")
    mesh = trimesh.load(full, process=False)
    keep = mesh.vertices[mesh.faces].mean(1)[:, 1] > mesh.vertices[:, 1].mean()  # the upper body
    part = str(tmp_path / "upper.obj")
    trimesh.Trimesh(mesh.vertices, mesh.faces[keep]).export(part)
    matcher = Matcher("auto", tta=0, cache_dir=str(tmp_path / "cache"), settings=DEFAULTS.replace(**{"refine.start": 0}))
    res = matcher.match(part, os.path.join(EXAMPLES, "human_run01_3k.obj"))
    assert res.info["partial"] and set(res.info["model_distances"]) == set(PARTIAL_MODELS)
    assert res.info["model"] == "faust_partial"  # B's spectrum is a person's
    by_loss = Matcher("auto", tta=0, cache_dir=str(tmp_path / "cache"), settings=DEFAULTS.replace(
        **{"refine.start": 0, "model_choice.partial_by_template": False}))
    res = by_loss.match(part, os.path.join(EXAMPLES, "human_run01_3k.obj"))
    assert res.info["partial"] and set(res.info["model_losses"]) == set(PARTIAL_MODELS)
    assert res.info["model"] == min(res.info["model_losses"], key=res.info["model_losses"].get)
    res = matcher.match(full, os.path.join(EXAMPLES, "human_run01_3k.obj"))
    assert not res.info["partial"] and set(res.info["model_distances"]) == {"faust", "smal"}
    assert Matcher("smal", tta=0, cache_dir=str(tmp_path / "cache"), settings=DEFAULTS.replace(**{"refine.start": 0})).match(
        part, full).info["model"] == "smal"  # a named model is used for a partial A too


def _evals(v, f, k=11):
    from fmatch_cli.io.mesh import validate
    from fmatch_cli.spectral.basis import compute_spectral

    return compute_spectral(validate("shape", np.asarray(v, float), np.asarray(f)), k).evals


def test_the_signature_ignores_placement_and_resolution():
    """Turned and rescaled: the same signature; the 13k remeshing of the 3k body: far nearer the
    3k body than the human and animal references are to each other."""
    import trimesh

    from fmatch_cli.geometry.rigid import random_rotation

    m3 = trimesh.load(os.path.join(EXAMPLES, "human_rest_3k.obj"), process=False)
    m13 = trimesh.load(os.path.join(EXAMPLES, "full", "human_rest.obj"), process=False)
    e3 = _evals(m3.vertices, m3.faces)
    turned = _evals(7.0 * m3.vertices @ random_rotation(np.random.default_rng(1)).T + 3.0, m3.faces)
    np.testing.assert_allclose(signature(turned), signature(e3), atol=1e-4)
    near = np.linalg.norm(signature(_evals(m13.vertices, m13.faces)) - signature(e3))
    ref = reference_evals()
    gap = np.linalg.norm(signature(ref["faust"][0]) - signature(ref["smal"][0]))
    assert near < 0.25 * gap
    for evals in (e3, _evals(m13.vertices, m13.faces)):
        d = spectral_distances(["faust", "smal", "faust_partial"], evals, evals)
        assert d["faust"] < d["smal"] and d["faust_partial"] == d["faust"]


def test_the_reference_file_is_checked(tmp_path):
    bad = tmp_path / "signatures.json"
    bad.write_text("{not json")
    e = np.arange(12, dtype=float)
    with pytest.raises(FmatchError, match="reference spectra are missing or corrupt"):
        spectral_distances(["faust"], e, e, path=str(bad))
    with pytest.raises(FmatchError, match="no reference spectra for model 'other'"):
        spectral_distances(["other"], e, e)
    with pytest.raises(FmatchError, match="needs 11 eigenvalues"):
        signature(e[:5])


def test_remade_training_shapes_go_to_their_kind(fmatch_data):
    """FAUST_r and SMAL_r training shapes decimated to a third, subdivided, stretched and
    decimated (anisotropic) and turned still go to their kind's model."""
    import igl
    import trimesh

    from fmatch_cli.io.mesh import load_mesh

    with open(os.path.join(fmatch_data, "SMAL_r", "train.txt")) as fh:
        animal = next(ln.strip() for ln in fh if ln.strip())
    for kind, path in (("faust", os.path.join(fmatch_data, "FAUST_r", "off", "tr_reg_013.off")),
                       ("smal", os.path.join(fmatch_data, "SMAL_r", "off", animal + ".off"))):
        m = load_mesh(path)
        v, f = m.vertices, m.faces
        s = np.array([4.0, 1.0, 1.0])
        stretched = igl.decimate(np.asfortranarray(v * s), np.asfortranarray(f.astype(np.int32)), len(f) // 2)
        remade = [igl.decimate(np.asfortranarray(v), np.asfortranarray(f.astype(np.int32)), len(f) // 3)[:2],
                  trimesh.remesh.subdivide(v, f), (stretched[0] / s, stretched[1]), (-2.0 * v[:, [2, 0, 1]], f)]
        for rv, rf in remade:
            e = _evals(rv, rf)
            d = spectral_distances(["faust", "smal"], e, _evals(v, f))
            assert min(d, key=d.get) == kind, (kind, d)
