"""Training throughput with 1 and N processes (DistributedDataParallel), in one run.

    python bench/train_scale.py [--nproc 2] [--device cpu|cuda] [--steps 30] [--data DIR]

Both runs train the default model (k=200, sample 800) from the same seed on the same shapes
(FAUST_r tr_reg_000-009 from --data / FMATCH_DATA, else the three CC0 example humans), through
the code `fmatch train` runs: one process as `fmatch train`, N as `fmatch train --nproc N`.
Pairs per second are counted from rank 0's step reports after --warmup steps, so process
start, shape loading and the first steps are left out. Writes bench/results/train_scale.json
and prints a markdown row for BENCHMARKS.md with the load average before and after (a loaded
machine gives lower ratios).
"""
import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
import torch  # noqa: E402

from fmatch_cli.train.distributed import TrainJob, run_single, train_spawned  # noqa: E402
from fmatch_cli.train.trainer import TrainConfig  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def shapes(data):
    files = [os.path.join(data, "FAUST_r", "off", f"tr_reg_{i:03d}.off") for i in range(10)]
    if all(os.path.exists(f) for f in files):
        return files, "FAUST_r tr_reg_000-009 (~5k vertices)"
    ex = os.path.join(HERE, "..", "examples", "meshes")
    return [os.path.join(ex, f) for f in ("human_rest_3k.obj", "human_run01_3k.obj", "human_fight01_3k.obj")], \
        "the CC0 example humans (3k vertices)"


def cpu_name():
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        return next(ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.startswith("Model name"))
    except (OSError, StopIteration):
        return platform.processor() or "unknown CPU"


def cpu_seconds(nproc) -> float:
    """CPU time so far of this process (one process) or of its spawned ranks (N)."""
    if nproc == 1:
        return time.process_time()
    tick, total = os.sysconf("SC_CLK_TCK"), 0.0
    for d in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{d}/stat") as fh:
                f = fh.read().rsplit(")", 1)[1].split()
            with open(f"/proc/{d}/cmdline", "rb") as fh:
                is_rank = b"spawn_main" in fh.read()
        except OSError:
            continue
        if int(f[1]) == os.getpid() and is_rank:
            total += (int(f[11]) + int(f[12])) / tick  # utime + stime
    return total


def throughput(job, nproc, warmup):
    """(pairs per second, CPU seconds per pair) of one run after its first `warmup` steps."""
    stamps = []
    on_step = lambda step, stats: stamps.append((step, time.perf_counter(), cpu_seconds(nproc)))
    if nproc == 1:
        run_single(job, on_step=on_step, log=lambda *a: None)
    else:
        train_spawned(job, nproc, on_step=on_step, log=lambda *a: None)
    (s0, t0, c0), (s1, t1, _), (s2, _, c2) = stamps[warmup - 1], stamps[-1], stamps[-2]
    # CPU time up to the last step but one: when the last report arrives, the ranks may have ended
    return nproc * (s1 - s0) / (t1 - t0), (c2 - c0) / (nproc * (s2 - s0))


def _independent(job_warmup):
    """One plain one-process run (in a worker process): its pairs per second after warm-up."""
    job, warmup = job_warmup
    torch.set_num_threads(1)
    stamps = []
    run_single(job, on_step=lambda step, stats: stamps.append((step, time.perf_counter())), log=lambda *a: None)
    (s0, t0), (s1, t1) = stamps[warmup - 1], stamps[-1]
    return (s1 - s0) / (t1 - t0)


def independent_throughput(jobs, warmup):
    """Pairs per second of len(jobs) unrelated one-process runs side by side, summed: what the
    machine gives N processes now, without any communication (the control for the ratio)."""
    import multiprocessing

    with multiprocessing.get_context("spawn").Pool(len(jobs)) as pool:
        return sum(pool.map(_independent, [(j, warmup) for j in jobs]))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nproc", type=int, default=2)
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--cache-dir", default=None, help="spectral cache [default: the user cache]")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "train_scale.json"))
    args = ap.parse_args()
    if args.warmup < 1 or args.steps <= args.warmup:
        ap.error("need 1 <= --warmup < --steps")
    torch.set_num_threads(1)
    from fmatch_cli.spectral.cache import default_cache_dir

    files, what = shapes(args.data)
    cache = args.cache_dir or default_cache_dir()
    load_before = os.getloadavg()
    rates, cpu = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in (1, args.nproc):
            cfg = TrainConfig(steps=args.steps, sample=800, checkpoint_every=1e9)  # the shipped recipe
            job = TrainJob(files, cfg, os.path.join(tmp, f"n{n}.pt"), cache_dir=cache, device=args.device)
            rates[n], cpu[n] = throughput(job, n, args.warmup)
            print(f"{n} process(es): {rates[n]:.3f} pairs/s, {cpu[n]:.2f} CPU s per pair", flush=True)
        jobs = [TrainJob(files, TrainConfig(steps=args.steps, sample=800, seed=i, checkpoint_every=1e9),
                         os.path.join(tmp, f"ind{i}.pt"), cache_dir=cache, device=args.device)
                for i in range(args.nproc)]
        control = independent_throughput(jobs, args.warmup)
        print(f"{args.nproc} independent one-process runs side by side: {control:.3f} pairs/s in all", flush=True)
    load_after = os.getloadavg()
    ratio = rates[args.nproc] / rates[1]
    device = cpu_name() if args.device == "cpu" else torch.cuda.get_device_name(0)
    row = dict(date=time.strftime("%Y-%m-%d"), device=device, cores=os.cpu_count(), shapes=what,
               nproc=args.nproc, steps=args.steps, warmup=args.warmup,
               pairs_per_s_1=round(rates[1], 4), pairs_per_s_n=round(rates[args.nproc], 4),
               ratio=round(ratio, 3), cpu_s_per_pair_1=round(cpu[1], 3),
               cpu_s_per_pair_n=round(cpu[args.nproc], 3), independent_pairs_per_s=round(control, 4),
               independent_ratio=round(control / rates[1], 3), load_before=[round(x, 2) for x in load_before],
               load_after=[round(x, 2) for x in load_after], torch=torch.__version__)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    tmp_out = args.out + ".tmp"
    with open(tmp_out, "w") as fh:
        json.dump(row, fh, indent=1)
    os.replace(tmp_out, args.out)
    print("| date | device | shapes | N | pairs/s, 1 process | pairs/s, N processes | ratio | "
          "CPU s per pair, 1 / N | N independent runs: pairs/s, ratio | load (1 min) before / after |")
    print("| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    print(f"| {row['date']} | {device} ({row['cores']} cores) | {what} | {args.nproc} | {rates[1]:.3f} | "
          f"{rates[args.nproc]:.3f} | {ratio:.2f}x | {cpu[1]:.2f} / {cpu[args.nproc]:.2f} | "
          f"{control:.3f}, {control / rates[1]:.2f}x | {load_before[0]:.1f} / {load_after[0]:.1f} |")


if __name__ == "__main__":
    main()
