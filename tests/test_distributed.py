"""Data-parallel training (fmatch train --nproc N): the same weights as one process that averages
the same pairs' gradients, resume across a change of N, Ctrl-C and a dead rank end the run."""
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

torch.set_num_threads(1)

from fmatch_cli.nn.checkpoint import read_checkpoint
from fmatch_cli.train.distributed import TrainJob, run_single, train_spawned
from fmatch_cli.nn.diffusion_net import ShapeOps
from fmatch_cli.nn.model import FMatchModel
from fmatch_cli.spectral.preprocess import load_shape
from fmatch_cli.train.trainer import TrainConfig, _lr_lambda, pair_step_loss

from test_train import SMALL, write_spheres

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def cfg(steps, **kw):
    # sample > 642 vertices: every vertex, so the losses draw nothing at random; a constant
    # learning rate, so runs of different lengths share one schedule
    return TrainConfig(steps=steps, k=30, sample=700, lr_min=1e-3, model=SMALL, checkpoint_every=1e9, **kw)


@pytest.fixture(scope="module")
def spheres(tmp_path_factory):
    folder = tmp_path_factory.mktemp("spheres")
    return write_spheres(str(folder)), str(folder / "cache")


def reference_weights(files, cache, config, pairs_per_step):
    """One process, plain autograd: step t averages the losses (so the gradients) of
    pairs_per_step[t] pairs taken in turn from the seeded pair stream."""
    ops = [ShapeOps.from_shape(load_shape(f, config.k, cache)[1]) for f in files]
    torch.manual_seed(config.seed)
    model = FMatchModel(input_type=config.input_type, **config.model)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(config))
    rng = np.random.default_rng(config.seed)
    for n in pairs_per_step:
        pairs = [rng.choice(len(ops), size=2, replace=False) for _ in range(n)]
        loss = sum(pair_step_loss(model, ops[i], ops[j], config.sample, None, config.weights)[0]
                   for i, j in pairs) / n
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return model.state_dict()


# Adam scales each weight's step to about the learning rate (1e-3) whatever its gradient, so a
# weight whose gradient is near 0 moves by rounding noise of the two processes' other summation
# order (seen up to 3e-5 on AVX2 CPUs); a gradient that is not averaged moves weights by ~1e-3.
TOL = 2e-4


def max_difference(a, b):
    """Largest weight difference, leaving out the diagonal of each A_im: its gradient is exactly
    0 (gx * -A_im gy + gy * A_im gx cancels per channel), so what Adam steps there is rounding
    noise scaled to the learning rate, in one process as in two."""
    out = 0.0
    for name in a:
        d = (a[name] - b[name]).abs()
        if name.endswith("A_im.weight"):
            d = d - torch.diag(torch.diag(d))
        out = max(out, float(d.max()))
    return out


def test_two_processes_average_the_gradients_stop_on_ctrl_c_and_resume_with_another_n(spheres, tmp_path):
    files, cache = spheres
    out = str(tmp_path / "ddp.pt")
    quiet = lambda *a: None
    # 2 steps in one process; resumed with 2 processes until a Ctrl-C; 2 more steps in one process
    run_single(TrainJob(files, cfg(2), out, cache_dir=cache), log=quiet)
    steps, ranks = [], []

    def interrupt(step, stats):  # one real SIGINT to the parent alone, as from Ctrl-C
        steps.append(step)
        if not ranks:
            ranks.extend(_rank_pids(os.getpid()))
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(KeyboardInterrupt):
        train_spawned(TrainJob(files, cfg(10 ** 5), out, cache_dir=cache, resume=True), 2,
                      on_step=interrupt, log=quiet)
    assert len(ranks) == 2 and not any(os.path.exists(f"/proc/{p}") for p in ranks)  # all ranks ended
    st = read_checkpoint(out)["train_state"]
    assert st["world_size"] == 2 and len(st["rank_states"]) == 1  # rank 1's random state is kept
    assert st["step"] == steps[-1] >= 3 and steps == list(range(3, st["step"] + 1))  # each step once
    n2 = st["step"] - 2
    ref = reference_weights(files, cache, cfg(6), [1, 1] + [2] * n2)
    assert max_difference(read_checkpoint(out)["model"], ref) < TOL
    res = run_single(TrainJob(files, cfg(st["step"] + 2), out, cache_dir=cache, resume=True), log=quiet)
    assert res["step"] == st["step"] + 2
    ref = reference_weights(files, cache, cfg(6), [1, 1] + [2] * n2 + [1, 1])
    assert max_difference(read_checkpoint(out)["model"], ref) < TOL
    ref_model = FMatchModel(**cfg(6).model)
    ref_model.load_state_dict(ref)
    assert res["learned"] == pytest.approx(ref_model.learned(), rel=1e-4)


def test_each_rank_takes_its_draw_of_pair_and_partial_shape(spheres, tmp_path):
    """With N ranks, the step's N draws (pair, and whether and which part is Y) are the N next
    draws of the one-process streams; rank r takes the r-th (DistTrainer._draw, no process group)."""
    from fmatch_cli.train.distributed import DistTrainer
    from fmatch_cli.train.trainer import Trainer

    files, cache = spheres
    make = lambda: Trainer(files, cfg(1, partial=0.5, partial_variants=2), str(tmp_path / "d.pt"), cache_dir=cache,
                           log=lambda *a: None)
    one = make()
    serial = [one._draw() for _ in range(16)]
    assert {v is None for _, _, v in serial} == {True, False}  # some steps full, some partial
    for rank in (0, 1):
        tr = make()
        tr.rank, tr.world = rank, 2
        assert [DistTrainer._draw(tr) for _ in range(8)] == serial[rank::2]


def _rank_pids(parent: int) -> list[int]:
    """The spawned training processes of `parent` (not multiprocessing's resource tracker)."""
    pids = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as fh:
                ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{d}/cmdline", "rb") as fh:
                cmd = fh.read()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == parent and b"spawn_main" in cmd:
            pids.append(int(d))
    return sorted(pids)


def test_a_dead_rank_ends_the_run_with_one_error_line(spheres, tmp_path):
    files, cache = spheres
    out = str(tmp_path / "dead.pt")
    env = dict(os.environ, PYTHONPATH=os.path.join(REPO, "src") + os.pathsep + os.environ.get("PYTHONPATH", ""),
               OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "fmatch_cli", "train", "--data", os.path.dirname(files[0]),
                             "--steps", "100000", "--k", "30", "--sample", "300", "--checkpoint-every", "0",
                             "--out", out, "--nproc", "2", "--cache-dir", cache, "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    deadline = time.monotonic() + 120
    while not os.path.exists(out):  # the first checkpoint: the ranks are training
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail("training did not start: " + proc.communicate()[1])
        time.sleep(0.2)
    ranks = _rank_pids(proc.pid)
    assert len(ranks) == 2
    os.kill(ranks[-1], signal.SIGKILL)
    try:
        _, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("the run went on for a minute after a rank died")
    assert proc.returncode not in (0, 130), err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "training process" in lines[0] and "SIGKILL" in lines[0], err
    assert "the last checkpoint" in lines[0]
    assert read_checkpoint(out)["train_state"]["world_size"] == 2  # still a valid checkpoint
