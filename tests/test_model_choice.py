"""model_choice: the shipped model whose unsupervised loss on a pair is lowest."""
import os

import torch

from fmatch_cli.checkpoint import installed_models, load_model
from fmatch_cli.match import Matcher
from fmatch_cli.model_choice import choose_model, pair_losses
from fmatch_cli.nn.diffusion_net import ShapeOps
from fmatch_cli.nn.model import FMatchModel
from fmatch_cli.preprocess import load_shape
from fmatch_cli.train import Trainer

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
    if len(installed_models()) < 2:
        import pytest

        pytest.skip("needs both shipped models")
    a, b = (os.path.join(EXAMPLES, f"human_{n}_3k.obj") for n in ("rest", "run01"))
    res = Matcher("auto", tta=0, cache_dir=str(tmp_path / "cache")).match(a, b)
    assert res.info["model"] == "faust"
    assert set(res.info["model_losses"]) == set(installed_models())
    assert Matcher("smal", tta=0, cache_dir=str(tmp_path / "cache")).match(a, b).info["model"] == "smal"
