"""train --bf16: the loss under bfloat16 autocast is close to float32's; refused without support."""
import os

import pytest
import torch

torch.set_num_threads(1)

from fmatch_cli.nn.diffusion_net import ShapeOps
from fmatch_cli.nn.model import FMatchModel
from fmatch_cli.spectral.preprocess import load_shape
from fmatch_cli.train.trainer import bf16_supported, pair_step_loss

from conftest import EXAMPLES, run_cli

HUMANS = [os.path.join(EXAMPLES, f) for f in ("human_rest_3k.obj", "human_run01_3k.obj")]


@pytest.mark.skipif(not bf16_supported(torch.device("cpu")), reason="this CPU has no bfloat16 support")
def test_bf16_loss_is_close_to_float32_and_keeps_the_dtypes(tmp_path):
    ops = [ShapeOps.from_shape(load_shape(f, 30, str(tmp_path))[1]) for f in HUMANS]
    torch.manual_seed(0)
    model = FMatchModel(width=32, c_out=64, k_eig=16)
    losses = {}
    for bf16 in (False, True):
        gen = torch.Generator().manual_seed(1)  # the same vertex samples
        loss, terms = pair_step_loss(model, ops[0], ops[1], 500, gen, bf16=bf16)
        assert loss.dtype == torch.float32  # solver and losses in float32
        loss.backward()
        losses[bf16] = float(loss.detach())
    assert all(p.grad.dtype == torch.float32 for p in model.parameters())
    assert losses[True] != losses[False]  # autocast really ran
    assert abs(losses[True] - losses[False]) < 1e-2 * abs(losses[False])


def test_bf16_is_refused_where_the_cpu_lacks_it(monkeypatch, tmp_path):
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    code, _, err = run_cli("train", "--data", EXAMPLES, "--bf16", "--device", "cpu", "--steps", "1",
                           "--out", tmp_path / "m.pt")
    assert code == 2, err
    assert "bfloat16" in err
    assert not os.path.exists(tmp_path / "m.pt")
