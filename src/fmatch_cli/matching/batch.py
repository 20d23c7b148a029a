"""Batch matching: pairs files, shards, the outputs still to write, and worker processes that
each load the models once (`fmatch match --pairs`)."""
from __future__ import annotations

import os
import time

import torch

from ..errors import FmatchError
from .pipeline import Matcher


def resolve_pairs(pairs_path: str, data: str | None = None) -> list[tuple[str, str]]:
    """Pairs file lines 'A B': mesh paths (relative to the current folder or to the pairs
    file), or shape names looked up as DATA/off/<name>.off or DATA/<name>.<ext>."""
    from ..io.map_files import _rows, read_text
    from ..io.mesh import MESH_EXTENSIONS

    toks, _ = _rows(pairs_path, read_text(pairs_path), 2, "pairs")
    base = os.path.dirname(os.path.abspath(pairs_path))

    def find(name):
        cands = [name, os.path.join(base, name)]
        if data:
            cands += [os.path.join(data, "off", name + ".off")]
            cands += [os.path.join(data, name + e) for e in MESH_EXTENSIONS] + [os.path.join(data, name)]
        for c in cands:
            if os.path.isfile(c):
                return c
        return name  # reported as a missing file when matched

    return [(find(a), find(b)) for a, b in toks]


def shard(items: list, spec: str | None) -> list:
    """'I/N' (1-based I) -> every N-th item starting at I-1."""
    if not spec:
        return items
    try:
        i, n = (int(x) for x in spec.split("/"))
        assert 1 <= i <= n
    except (ValueError, AssertionError):
        raise FmatchError(f"--shard '{spec}': expected I/N with 1 <= I <= N") from None
    return items[i - 1::n]


_worker = {}


def _init_worker(kwargs, partial=None):
    torch.set_num_threads(1)
    _worker["m"], _worker["partial"] = Matcher(**kwargs), partial


def _init_pool_worker(kwargs, partial=None):
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle (see run_batch)
    _init_worker(kwargs, partial)


def _run_pair(job):
    """Match one pair and write its outputs; returns (index, error or None, seconds, the map's
    confidence or None)."""
    from ..io.map_files import write_map

    idx, a, b, out, out_ba = job
    t0 = time.perf_counter()
    try:
        res = _worker["m"].match(a, b, both=out_ba is not None, partial=_worker.get("partial"))
        write_map(out, res.p2p_ab)
        if out_ba is not None:
            write_map(out_ba, res.p2p_ba)
        return idx, None, time.perf_counter() - t0, res.info["confidence"]
    except FmatchError as exc:
        return idx, str(exc), time.perf_counter() - t0, None
    except Exception as exc:  # one broken pair must not end the batch; it is reported with the rest
        return idx, f"internal error ({type(exc).__name__}: {str(exc)[:200]})", time.perf_counter() - t0, None


def batch_jobs(pairs, out_dir: str, ext: str = ".txt", both: bool = False):
    """(index, a, b, out path, out path of B -> A or None) for the pairs whose outputs are missing.

    Outputs are named from the file stems (<A>__<B>); two pairs whose different files would
    write one output (folders with the same file names) are an InputError, before any work."""
    from ..errors import InputError
    from ..io.map_files import pair_output_name

    jobs, writer = [], {}
    for i, (a, b) in enumerate(pairs):
        out = os.path.join(out_dir, pair_output_name(a, b, ext))
        out_ba = os.path.join(out_dir, pair_output_name(b, a, ext)) if both else None
        repeat = out in writer and (out_ba is None or out_ba in writer)
        for path, src in ((out, (a, b)), (out_ba, (b, a))):
            if path is None:
                continue
            src = tuple(os.path.abspath(x) for x in src)
            if writer.setdefault(path, (i, src))[1] != src:
                j, other = writer[path]
                raise InputError(f"pairs {j + 1} and {i + 1} would both write {os.path.basename(path)} "
                                 f"({other[0]} -> {other[1]}, {src[0]} -> {src[1]}): outputs are named "
                                 "from the file names, so give the meshes distinct names")
        if repeat or (os.path.exists(out) and (out_ba is None or os.path.exists(out_ba))):
            continue  # a pair listed again, or done before
        jobs.append((i, a, b, out, out_ba))
    return jobs


def run_batch(jobs, matcher_kwargs: dict, n_jobs: int = 1, on_done=None, partial: bool | None = None) -> list[tuple]:
    """Run jobs with one model load per process; returns [(index, error, seconds, confidence)]. partial:
    Matcher.match's partial for every pair (None: detected per pair)."""
    results = []
    if n_jobs <= 1:
        _init_worker(matcher_kwargs, partial)
        for job in jobs:
            results.append(_run_pair(job))
            if on_done:
                on_done(results[-1])
        return results
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ex = ProcessPoolExecutor(max_workers=n_jobs, initializer=_init_pool_worker,
                             initargs=(matcher_kwargs, partial))
    try:
        futs = [ex.submit(_run_pair, j) for j in jobs]
        for f in as_completed(futs):
            results.append(f.result())
            if on_done:
                on_done(results[-1])
    except BaseException:
        # Ctrl-C (or a failure): pairs not started are dropped; those in flight finish, so
        # no half-written output is left (each output is written atomically)
        ex.shutdown(wait=True, cancel_futures=True)
        raise
    ex.shutdown(wait=True)
    return results
