"""Data-parallel training over processes with torch DistributedDataParallel.

N processes (ranks) train one model together: at every step each rank takes its own pair
from one seeded pair stream (all ranks draw the step's N pairs, rank r trains on the r-th; with
--partial and --remesh, each draw also decides from one partial and one remeshing stream
whether its Y is a partial shape or a remeshed copy), DDP averages the gradients, and every
rank takes the same Adam step, so the weights and the learned lambda and gamma stay identical.
Backends: gloo on the CPU (one thread per process), nccl on CUDA (one GPU per process). Rank 0
alone writes checkpoints and reports progress; a checkpoint holds the random state of every
rank, so --resume continues exactly with the same N, and with another N continues the same pair
stream (new ranks start fresh sample streams seeded by the seed, their rank and the step).

Two ways in: `fmatch train --nproc N` starts the N ranks on this machine with
torch.multiprocessing (`spawn`); `torchrun ... -m fmatch_cli train` makes the fmatch process
itself a rank (RANK, WORLD_SIZE, LOCAL_RANK from torch.distributed.elastic).

Per step the ranks agree once on (stop, save now) with one small all-reduce: a Ctrl-C seen by
any rank stops all of them after the same step, with a checkpoint. Collectives time out after
FMATCH_DIST_TIMEOUT seconds (default 600); a rank that dies ends the others at their next
collective, and the parent of --nproc stops the rest and reports which rank died.
"""
from __future__ import annotations

import datetime
import logging
import os
import re
import signal
import tempfile
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from ..errors import FmatchError, TrainingFailed
from .trainer import (TrainConfig, Trainer, Validator, pair_step_loss, partial_pool, remesh_pool,
                      select_device)

DEFAULT_TIMEOUT = 600.0
GRACE_SECONDS = 10.0  # how long the others may take to end after one rank failed


@dataclass
class TrainJob:
    """Everything a training run needs, in a form that can be sent to spawned processes."""

    files: list
    cfg: TrainConfig
    out: str
    cache_dir: str | None = None
    device: str = "auto"
    resume: bool = False
    init: str | None = None
    val_pairs: list = field(default_factory=list)  # [(mesh_a, mesh_b, gt_a, gt_b)]
    val_every: int = 500


def elastic_rank() -> tuple[int, int, int] | None:
    """(rank, world size, local rank) when this process was started by torchrun, else None."""
    env = os.environ
    if "RANK" not in env or "WORLD_SIZE" not in env or "MASTER_ADDR" not in env:
        return None
    return int(env["RANK"]), int(env["WORLD_SIZE"]), int(env.get("LOCAL_RANK", 0))


def timeout() -> datetime.timedelta:
    raw = os.environ.get("FMATCH_DIST_TIMEOUT", "")
    try:
        sec = float(raw) if raw else DEFAULT_TIMEOUT
    except ValueError:
        raise FmatchError(f"FMATCH_DIST_TIMEOUT={raw}: not a number of seconds") from None
    return datetime.timedelta(seconds=max(sec, 1.0))


def rank_device(device: str, local_rank: int, world: int) -> torch.device:
    """The device of one rank: cuda:LOCAL_RANK (one GPU per process) or the CPU."""
    dev = select_device(device)
    if dev.type != "cuda":
        return torch.device("cpu")
    if dev.index is None:
        count = torch.cuda.device_count()
        if local_rank >= count:
            raise FmatchError(f"{world} processes per node need {world} GPUs; this node has {count}")
        dev = torch.device("cuda", local_rank)
    torch.cuda.set_device(dev)
    return dev


class PairLoss(nn.Module):
    """The model's loss on one pair as a forward(), so DistributedDataParallel can wrap it."""

    def __init__(self, model, sample: int, weights: dict, bf16: bool = False):
        super().__init__()
        self.model, self.sample, self.weights, self.bf16 = model, sample, weights, bf16

    def forward(self, ops_x, ops_y, generator, augment: bool, partial_y=None):
        return pair_step_loss(self.model, ops_x, ops_y, self.sample, generator, self.weights, augment=augment,
                              bf16=self.bf16, partial_y=partial_y)


def _seed(*words: int) -> int:
    return int(np.random.SeedSequence([int(w) for w in words]).generate_state(1)[0])


class DistTrainer(Trainer):
    """A Trainer that is rank `rank` of `world` in an initialised process group."""

    def __init__(self, files, cfg: TrainConfig, out: str, rank: int, world: int, **kw):
        import torch.distributed as dist

        self.rank, self.world, self._dist = rank, world, dist
        super().__init__(files, cfg, out, **kw)
        if rank > 0 and not self._resumed_rank:
            self._fresh_rank_streams(cfg.seed, rank)
        self.ddp = nn.parallel.DistributedDataParallel(PairLoss(self.model, cfg.sample, cfg.weights, cfg.bf16))

    _resumed_rank = False

    def _fill_pool_cache(self, meshes, cache_dir, on_done):
        """Each rank computes its share of the pools' spectra (partial, remeshed) into the
        shared cache, then all wait for each other and read the whole pools from it (with no
        cache, each rank computes them all)."""
        if cache_dir is None:
            return
        cfg, shard = self.cfg, (self.rank, self.world)
        if cfg.partial > 0:
            partial_pool(meshes, self.names, cfg.k, cfg.partial_variants, cfg.seed, cache_dir, self.device,
                         on_done[0], shard=shard, min_area=cfg.partial_min_area, n_holes=cfg.partial_holes)
        if cfg.remesh > 0:
            remesh_pool(meshes, self.names, cfg.k, cfg.remesh_variants, cfg.seed, cache_dir, self.device,
                        on_done[1], shard=shard)
        self._dist.barrier()

    def _fresh_rank_streams(self, *words):
        """Rank r > 0 samples vertices (and augments) from its own seeded streams."""
        self.gen.manual_seed(_seed(*words))
        torch.manual_seed(_seed(*words, 1))

    def _draw(self):
        draws = [Trainer._draw(self) for _ in range(self.world)]  # the step's N draws (pair, its Y)
        return draws[self.rank]

    def _loss(self, ops_x, ops_y, augment, partial_y=None):
        return self.ddp(ops_x, ops_y, self.gen, augment, partial_y)

    def _flag_tensor(self, values):
        dev = self.device if self.device.type == "cuda" else "cpu"
        return torch.tensor(values, dtype=torch.float32, device=dev)

    def _control(self, save_due):
        flags = self._flag_tensor([float(bool(self.stop)), float(save_due and self.rank == 0)])
        self._dist.all_reduce(flags, op=self._dist.ReduceOp.MAX)
        return bool(flags[0] > 0), bool(flags[1] > 0)

    def _set_rank_state(self, st):
        if self.rank == 0:
            super()._set_rank_state(st)
        elif self.rank - 1 < len(st.get("rank_states", [])):
            super()._set_rank_state(st["rank_states"][self.rank - 1])
        else:  # a rank the saved run did not have
            self._fresh_rank_streams(self.cfg.seed, self.rank, int(st["step"]))
        self._resumed_rank = True

    def _train_state(self):
        states = [None] * self.world
        self._dist.all_gather_object(states, self._rank_state())
        st = super()._train_state()
        st["rank_states"] = [{k: v.cpu() for k, v in s.items()} for s in states[1:]]
        st["world_size"] = self.world
        return st

    def save(self, path=None):
        state = self._train_state()  # a collective: every rank takes part
        if self.rank == 0:
            self._write(path, state)

    def check_identical(self):
        """Raise when the ranks' weights differ (they must not: same start, same steps)."""
        with torch.no_grad():
            flat = torch.cat([p.detach().reshape(-1).double().cpu() for p in self.model.parameters()])
            sig = [float(flat.sum()), float((flat * flat).sum())]
        sigs = [None] * self.world
        self._dist.all_gather_object(sigs, sig)
        if any(s != sigs[0] for s in sigs):
            raise FmatchError(f"the training processes' weights differ at step {self.step}")


class ShardedValidator:
    """The validation pairs split over the ranks; every rank returns the mean over all pairs
    (the per-pair errors are gathered and averaged in the pairs' order, as one process does)."""

    def __init__(self, pairs, k, cache_dir, device, rank: int, world: int):
        import torch.distributed as dist

        self._dist, self.world, self.n = dist, world, len(pairs)
        self.local = Validator(pairs[rank::world], k, cache_dir, device)

    def __call__(self, model) -> float:
        parts = [None] * self.world
        self._dist.all_gather_object(parts, self.local.errors(model))
        errs = [parts[i % self.world][i // self.world] for i in range(self.n)]
        return float(np.mean(errs))


def run_rank(job: TrainJob, rank: int, world: int, local_rank: int, init_method: str = "env://",
             on_step=None, on_start=None, log=print, stop: list | None = None, on_pool=None) -> dict:
    """Train as one rank: join the process group, train, leave it. Rank 0 reports through
    on_step / on_start / log / on_pool (the pools' progress); the others say nothing. `stop`: a
    list that signal handlers fill before the training loop starts (it becomes the trainer's).
    Returns result()."""
    import torch.distributed as dist

    torch.set_num_threads(1)
    dev = rank_device(job.device, local_rank, world)
    backend = "nccl" if dev.type == "cuda" else "gloo"
    dist.init_process_group(backend, init_method=init_method, rank=rank, world_size=world, timeout=timeout(),
                            **({"device_id": dev} if dev.type == "cuda" else {}))
    try:
        main = rank == 0
        validator = ShardedValidator(job.val_pairs, job.cfg.k, job.cache_dir, dev, rank, world) if job.val_pairs else None
        trainer = DistTrainer(job.files, job.cfg, job.out, rank, world, cache_dir=job.cache_dir, device=dev,
                              resume=job.resume, on_step=on_step if main else None,
                              log=log if main else (lambda *a: None), validator=validator,
                              val_every=job.val_every, init=job.init, on_pool=on_pool if main else None)
        if stop is not None:
            trainer.stop = stop
        if main and on_start:
            on_start(trainer.step)
        stats = trainer.run()
        trainer.check_identical()
        return result(trainer, stats)
    except RuntimeError as exc:
        if not _lost_peer(exc):
            raise
        why = re.sub(r"^\[[^\]]*\]\s*", "", _one_line(exc)).split(". ")[0][:120]  # gloo starts with [file:line]
        raise TrainingFailed(f"training process {rank} of {world} lost the others ({why}); "
                             f"{_last_step(job.out)}") from None
    finally:
        dist.destroy_process_group()


def _lost_peer(exc: RuntimeError) -> bool:
    """A collective failed: a peer closed its connection, or the timeout passed."""
    import torch.distributed as dist

    msg = str(exc).lower()
    return isinstance(exc, dist.DistError) or "gloo" in msg or "nccl" in msg or "timed out" in msg


def result(trainer: Trainer, stats: dict) -> dict:
    return dict(step=trainer.step, learned=trainer.model.learned(), stats=stats)


def run_single(job: TrainJob, on_step=None, on_start=None, log=print, on_pool=None) -> dict:
    """The one-process run (no process group)."""
    dev = select_device(job.device)
    validator = Validator(job.val_pairs, job.cfg.k, job.cache_dir, dev) if job.val_pairs else None
    trainer = Trainer(job.files, job.cfg, job.out, cache_dir=job.cache_dir, device=dev, resume=job.resume,
                      on_step=on_step, log=log, validator=validator, val_every=job.val_every, init=job.init,
                      on_pool=on_pool)
    if on_start:
        on_start(trainer.step)
    return result(trainer, trainer.run())


# ----------------------------------------------------------------------------- fmatch train --nproc N


def _one_line(exc: BaseException) -> str:
    return (" ".join(str(exc).split()) or type(exc).__name__)[:200]


def _spawned_rank(rank: int, world: int, job: TrainJob, init_method: str, queue):
    """Body of one process started by train_spawned: reports to the parent through `queue`."""
    early = []  # a Ctrl-C before the training loop: stop after its first step
    signal.signal(signal.SIGINT, lambda s, f: early.append(s))
    signal.signal(signal.SIGTERM, lambda s, f: early.append(s))
    send = lambda *msg: queue.put(msg)
    try:
        on_step = lambda step, stats: send("step", step, stats)
        on_start = lambda step: send("start", step)
        log = lambda *a: send("log", " ".join(str(x) for x in a))
        on_pool = lambda done, total: send("pool", done, total)
        res = run_rank(job, rank, world, rank, init_method, on_step, on_start, log, stop=early, on_pool=on_pool)
        send("done", rank, res)
    except KeyboardInterrupt:
        send("interrupted", rank)
    except TrainingFailed as exc:  # lost the others: the parent names the rank that died first
        send("lost", rank, str(exc))
        os._exit(exc.exit_code)
    except FmatchError as exc:
        send("error", rank, str(exc), exc.exit_code)
        os._exit(exc.exit_code)
    except BaseException as exc:  # a peer died (gloo raises), out of memory, a bug
        send("crash", rank, f"{type(exc).__name__}: {_one_line(exc)}")
        os._exit(1)


def _last_step(out: str) -> str:
    from ..nn.checkpoint import read_checkpoint

    try:
        return f"the last checkpoint {out} is at step {read_checkpoint(out)['train_state']['step']}"
    except (FmatchError, KeyError, TypeError):
        return f"no checkpoint was written to {out}"


def train_spawned(job: TrainJob, nproc: int, on_step=None, on_start=None, log=print, on_pool=None) -> dict:
    """Run N ranks on this machine with torch.multiprocessing and wait for them.

    The parent shows rank 0's progress, forwards Ctrl-C (SIGINT / SIGTERM) to every rank
    (they stop after the same step and rank 0 saves), and when a rank dies stops the others
    and raises TrainingFailed naming it."""
    import torch.multiprocessing as mp
    from torch.multiprocessing.spawn import ProcessException

    dev = select_device(job.device)  # a bad --device fails here, before any process starts
    if dev.type == "cuda" and dev.index is None and torch.cuda.device_count() < nproc:
        raise FmatchError(f"--nproc {nproc} needs {nproc} GPUs; this machine has {torch.cuda.device_count()}")

    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")  # spawned ranks start with this environment
    logging.getLogger("torch.multiprocessing.spawn").setLevel(logging.ERROR)  # its "Terminating ..." lines
    queue = mp.get_context("spawn").Queue()
    results, errors, interrupted = {}, [], []
    with tempfile.TemporaryDirectory(prefix="fmatch-ddp-") as tmp:
        init = "file://" + os.path.join(tmp, "store")
        ctx = mp.start_processes(_spawned_rank, args=(nproc, job, init, queue), nprocs=nproc, join=False,
                                 start_method="spawn")

        def forward(signum, frame):
            interrupted.append(signum)
            for pid in ctx.pids():
                try:
                    os.kill(pid, signal.SIGKILL if len(interrupted) > 1 else signum)  # a second Ctrl-C kills
                except ProcessLookupError:
                    pass

        old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}

        def drain():
            while True:
                try:
                    msg = queue.get_nowait()
                except Exception:  # queue.Empty
                    return
                kind = msg[0]
                if kind == "step" and on_step:
                    on_step(msg[1], msg[2])
                elif kind == "start" and on_start:
                    on_start(msg[1])
                elif kind == "pool" and on_pool:
                    on_pool(msg[1], msg[2])
                elif kind == "log":
                    log(msg[1])
                elif kind == "done":
                    results[msg[1]] = msg[2]
                elif kind in ("error", "crash", "lost"):
                    errors.append(msg)

        failure = None
        try:
            while True:
                try:
                    finished = ctx.join(timeout=0.2, grace_period=GRACE_SECONDS)
                except ProcessException as exc:
                    failure = exc
                    break
                finally:
                    drain()
                if finished:
                    break
            time.sleep(0.1)  # the last messages of the queue's feeder threads
            drain()
        finally:
            for s, h in old.items():
                signal.signal(s, h)
    if interrupted:  # a second Ctrl-C kills the ranks: still an interruption
        raise KeyboardInterrupt
    if failure is not None:
        user = [e for e in errors if e[0] == "error"]
        if user:  # a rank stopped on bad input (e.g. a non-finite loss): its message and exit code
            err = FmatchError(user[0][2])
            err.exit_code = user[0][3]
            raise err
        if getattr(failure, "signal_name", None):
            why = f"was killed by {failure.signal_name}"
        else:
            own = [e for e in errors if e[1] == failure.error_index]
            if own and own[0][0] == "lost":  # e.g. a collective timed out: that rank's own message
                raise TrainingFailed(own[0][2])
            why = f"failed ({own[0][2]})" if own else f"ended with exit code {getattr(failure, 'exit_code', '?')}"
        raise TrainingFailed(f"training process {failure.error_index} of {nproc} {why}; {_last_step(job.out)}")
    if 0 not in results:
        raise KeyboardInterrupt  # the ranks stopped on a signal of their own
    return results[0]


def train(job: TrainJob, nproc: int = 1, on_step=None, on_start=None, log=print, on_pool=None) -> dict:
    """`fmatch train`: one process, N spawned ranks, or this process as a torchrun rank.
    on_pool(done, total): progress of the pools (--partial, --remesh). Returns dict(step, learned,
    stats) (on torchrun ranks other than 0, that rank's view)."""
    el = elastic_rank()
    if el is not None and el[1] > 1:
        if nproc > 1:
            raise FmatchError("--nproc is for a run on one machine; under torchrun use --nproc-per-node")
        return run_rank(job, *el, on_step=on_step, on_start=on_start, log=log, on_pool=on_pool)
    if nproc > 1:
        return train_spawned(job, nproc, on_step, on_start, log, on_pool)
    return run_single(job, on_step, on_start, log, on_pool)


def is_main_process() -> bool:
    """False on the torchrun ranks other than 0 (they print nothing)."""
    el = elastic_rank()
    return el is None or el[0] == 0
