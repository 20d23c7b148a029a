"""model_choice: the shipped model whose unsupervised loss on a pair is lowest."""
import os

import pytest
import torch

from fmatch_cli.nn.checkpoint import PARTIAL_MODELS, installed_models, load_model
from fmatch_cli.matching import Matcher
from fmatch_cli.settings import DEFAULTS
from fmatch_cli.matching.model_choice import choose_model, pair_losses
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
    assert set(res.info["model_losses"]) == set(installed_models()) - set(PARTIAL_MODELS)  # full shapes: no partial model
    assert Matcher("smal", tta=0, cache_dir=str(tmp_path / "cache")).match(a, b).info["model"] == "smal"


@pytest.mark.slow  # over 10 s: `pytest -m 'not slow'` skips it
def test_auto_matches_a_partial_a_with_a_partial_model(tmp_path, monkeypatch):
    """With shipped partial-shape models installed, `--model auto` chooses among them for a
    partial A and among the full-shape models otherwise; a named model is used as it is."""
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
    assert res.info["partial"] and set(res.info["model_losses"]) == set(PARTIAL_MODELS)
    assert res.info["model"] == min(res.info["model_losses"], key=res.info["model_losses"].get)
    res = matcher.match(full, os.path.join(EXAMPLES, "human_run01_3k.obj"))
    assert not res.info["partial"] and set(res.info["model_losses"]) == {"faust", "smal"}
    assert Matcher("smal", tta=0, cache_dir=str(tmp_path / "cache"), settings=DEFAULTS.replace(**{"refine.start": 0})).match(
        part, full).info["model"] == "smal"  # a named model is used for a partial A too
