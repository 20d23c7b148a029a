"""Speed benchmark: preprocessing, match without / with TTA, and a training step, by mesh size.

    python bench/speed.py [--sizes 5k,50k,200k] [--repeats 3] [--tta auto,30] [--train-steps 3]
    python bench/speed.py --markdown-only   # rewrite the Speed section of BENCHMARKS.md from speed.json

Meshes: ~5k is FAUST_r tr_reg_080 -> 085 (or the 3k CC0 examples without the data); ~50k and
~200k are the CC0 MakeHuman body (examples/meshes/full, 13k vertices) midpoint-subdivided once and twice, rest -> run pose. Each measurement runs the real
`fmatch` command in a fresh process; the table gives median wall seconds over --repeats runs and
the peak resident memory of that process. The training step (the shipped model's architecture,
sampled losses, backward, Adam, on the pair) runs in a fresh process too: the median of
--train-steps steps after one warm-up step. Results: bench/results/speed.json and the "Speed"
section of BENCHMARKS.md.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
CC0 = os.path.join(HERE, "..", "examples", "meshes", "full")  # the 13k CC0 human, two poses
EXAMPLES = os.path.join(HERE, "..", "examples", "meshes")


def make_meshes(size: str, folder: str):
    """(rest, run) OBJ paths with ~size vertices and the same connectivity."""
    import trimesh

    if size == "5k":
        # ~5k: a FAUST_r test pair where the benchmark data is present, else the 3k CC0 examples
        data = os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data"))
        a = os.path.join(data, "FAUST_r", "off", "tr_reg_080.off")
        b = os.path.join(data, "FAUST_r", "off", "tr_reg_085.off")
        if os.path.exists(a) and os.path.exists(b):
            return a, b
        return os.path.join(EXAMPLES, "human_rest_3k.obj"), os.path.join(EXAMPLES, "human_run01_3k.obj")
    levels = {"50k": 1, "200k": 2}[size]
    out = []
    for name in ("human_rest.obj", "human_run01.obj"):
        m = trimesh.load(os.path.join(CC0, name), process=False, force="mesh")
        v, f = m.vertices, m.faces
        for _ in range(levels):
            v, f = trimesh.remesh.subdivide(v, f)
        p = os.path.join(folder, f"{size}_{name}")
        trimesh.Trimesh(v, f, process=False).export(p)
        out.append(p)
    return tuple(out)


def timed(cmd, env):
    """(wall seconds, peak RSS MB) of one command in a fresh process; the peak is that child's
    own (os.wait4), not the maximum over all children so far."""
    with tempfile.TemporaryFile("w+") as err:
        t = time.perf_counter()
        p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=err, text=True)
        _, status, usage = os.wait4(p.pid, 0)
        dt = time.perf_counter() - t
        p.returncode = os.waitstatus_to_exitcode(status)
        if p.returncode != 0:
            err.seek(0)
            raise RuntimeError(f"{' '.join(cmd)} failed: {err.read().strip()[-300:]}")
    return dt, usage.ru_maxrss / 1024.0


def batch_pairs(size: str, a: str, b: str) -> list[tuple[str, str]]:
    """Pairs for the batch-mode column: ten FAUST_r test pairs at 5k where the data is present,
    else the pair both ways round."""
    data = os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data"))
    off = os.path.join(data, "FAUST_r", "off")
    if size == "5k" and os.path.isdir(off):
        return [(os.path.join(off, f"tr_reg_{80 + i:03d}.off"), os.path.join(off, f"tr_reg_{90 + i:03d}.off"))
                for i in range(10)]
    return [(a, b), (b, a)]


def batch_seconds_per_pair(fm, pairs, tmp, env, repeats: int) -> float:
    """Median over repeats of (T(all pairs) - T(first pair)) / (pairs - 1) for one
    `fmatch match --pairs` process each, warm cache, no TTA: the cost of one more pair in a
    batch, without process start, imports and model load."""
    files = []
    for n in (1, len(pairs)):
        f = os.path.join(tmp, f"pairs{n}.txt")
        with open(f, "w") as fh:
            fh.writelines(f"{x} {y}\n" for x, y in pairs[:n])
        files.append(f)
    run = lambda f, d: timed(fm + ["match", "--pairs", f, "--out-dir", os.path.join(tmp, d), "--tta", "0", "-q"], env)[0]
    run(files[1], "batch-warmup")  # fills the cache for every shape
    per = []
    for r in range(repeats):
        t1, tn = run(files[0], f"b1-{r}"), run(files[1], f"bn-{r}")
        per.append((tn - t1) / (len(pairs) - 1))
    return statistics.median(per)


def train_step_seconds(a: str, b: str, steps: int, sample: int = 800) -> None:
    """Child process: prints the median seconds of `steps` training steps on the pair (a, b)
    and its own peak memory, as JSON."""
    import torch

    from fmatch_cli.nn.diffusion_net import ShapeOps
    from fmatch_cli.nn.model import FMatchModel
    from fmatch_cli.spectral.preprocess import load_shape
    from fmatch_cli.train.trainer import pair_step_loss

    torch.set_num_threads(1)
    ops = [ShapeOps.from_shape(load_shape(p)[1]) for p in (a, b)]
    model = FMatchModel()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(0)
    times = []
    for _ in range(steps + 1):
        t = time.perf_counter()
        loss, _ = pair_step_loss(model, ops[0], ops[1], sample, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(json.dumps(dict(seconds=statistics.median(times[1:]), peak_mb=peak)))


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--train-step-child":
        return train_step_seconds(sys.argv[2], sys.argv[3], int(sys.argv[4]))
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="5k,50k,200k")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--tta", default="auto,30", help="TTA step counts or auto, comma-separated (one column each)")
    ap.add_argument("--train-steps", type=int, default=3, help="timed training steps per size (0: skip)")
    ap.add_argument("--train-max-vertices", type=int, default=60000,
                    help="no training step above this size (its autograd memory grows ~150 KB per vertex: "
                         "7.3 GB at 50k, so ~30 GB at 200k)")
    ap.add_argument("--markdown-only", action="store_true", help="rewrite the section from speed.json")
    args = ap.parse_args()
    fm = [sys.executable, "-m", "fmatch_cli.cli"]
    res_path = os.path.join(HERE, "results", "speed.json")
    results = {}
    if os.path.exists(res_path):  # sizes not measured now are kept from the last run
        with open(res_path) as fh:
            results = json.load(fh)
    if args.markdown_only:
        return write_markdown(results)
    command = "python bench/speed.py " + " ".join(sys.argv[1:])
    from fmatch_cli.io.mesh import load_mesh

    ttas = [x if x == "auto" else int(x) for x in str(args.tta).split(",") if x]
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes.split(","):
            a, b = make_meshes(size, tmp)
            env = dict(os.environ, FMATCH_CACHE=os.path.join(tmp, f"cache-{size}"))
            row = {}
            cold, warm = [], []
            tta = {n: [] for n in ttas}
            for r in range(args.repeats):
                env_cold = dict(env, FMATCH_CACHE=os.path.join(tmp, f"cold-{size}-{r}"))
                cold.append(timed(fm + ["match", a, b, "-o", os.path.join(tmp, "c.txt"), "--tta", "0", "-q"], env_cold))
            timed(fm + ["preprocess", a, b, "-q"], env)  # fills the warm cache (untimed)
            for _ in range(args.repeats):
                warm.append(timed(fm + ["match", a, b, "-o", os.path.join(tmp, "c.txt"), "--tta", "0", "-q"], env))
            for _ in range(args.repeats if size == "5k" else 1):  # TTA runs are long: once above 5k
                for n in ttas:
                    tta[n].append(timed(fm + ["match", a, b, "-o", os.path.join(tmp, "c.txt"), "--tta", str(n), "-q"],
                                        env))
            step_s = None
            n_vertices = load_mesh(a).n_vertices
            if args.train_steps and n_vertices > args.train_max_vertices:
                row["note"] = (f"no training step: {n_vertices} vertices > --train-max-vertices "
                               f"{args.train_max_vertices} (memory)")
            elif args.train_steps:  # warm cache: the step alone, after one warm-up step
                r = subprocess.run([sys.executable, __file__, "--train-step-child", a, b, str(args.train_steps)],
                                   env=env, capture_output=True, text=True)
                if r.returncode != 0:
                    raise RuntimeError(f"training step at {size} failed: {r.stderr.strip()[-300:]}")
                step_s = json.loads(r.stdout.strip().splitlines()[-1])
            med = lambda xs: statistics.median(x[0] for x in xs)
            row["match, cold cache (preprocess both + match, no TTA)"] = med(cold)
            row["match, warm cache, no TTA"] = med(warm)
            for n in ttas:
                row[f"match, warm cache, TTA {n}"] = med(tta[n])
            if size == "5k":
                row["batch (--pairs), warm, no TTA, s per pair"] = batch_seconds_per_pair(
                    fm, batch_pairs(size, a, b), tmp, env, args.repeats)
            row["peak MB (match runs)"] = max(x[1] for x in cold + warm + [t for n in ttas for t in tta[n]])
            if step_s is not None:
                row["training step (s)"] = step_s["seconds"]
                row["training step peak MB"] = step_s["peak_mb"]
            row["vertices"] = n_vertices
            row["command"] = command
            sys.path.insert(0, HERE)
            from accuracy import cpu_name, git_commit

            row["cpu"] = cpu_name()
            row["commit"] = git_commit()
            results[size] = row
            print(size, json.dumps(row), flush=True)
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    with open(res_path, "w") as fh:
        json.dump(results, fh, indent=1)
    write_markdown(results)


def write_markdown(results):
    lines = ["## Speed", "", "Median wall seconds of the real `fmatch match` command in a fresh process "
             "(model load included), peak resident memory, one torch thread. Each row's command, CPU and the "
             "commit it measured are listed below the table; compare rows of one CPU only.", ""]
    skip = ("vertices", "command", "note", "cpu", "commit")
    keys = list(dict.fromkeys(k for row in results.values() for k in row if k not in skip))
    lines.append("| mesh | vertices | " + " | ".join(keys) + " |")
    lines.append("|---|---|" + "---|" * len(keys))
    for size, row in results.items():
        cells = [f"{row[k]:.2f}" if k in row else "not run" for k in keys]
        lines.append(f"| {size} | {row['vertices']} | " + " | ".join(cells) + " |")
    lines.append("")
    for size, row in results.items():
        at = f", commit {row['commit']}" if row.get("commit") else ""
        lines.append(f"- {size} ({row.get('cpu', 'CPU not recorded')}{at}): `{row['command']}`"
                     + (f"; {row['note']}" if row.get("note") else ""))
    from accuracy import replace_section

    replace_section(os.path.join(HERE, "..", "BENCHMARKS.md"), "Speed", "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
