"""Speed benchmark: preprocessing, match without / with TTA, and a training step, by mesh size.

    python bench/speed.py [--sizes 5k,50k,200k] [--repeats 3] [--tta auto,30] [--train-steps 3]
    python bench/speed.py --markdown-only   # rewrite the Speed section of BENCHMARKS.md from speed.json
    python bench/speed.py --urssm DIR --repeats 3   # against URSSM (bench/urssm_peer.py), and batch mode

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


def batch_runs(fm, pairs, tmp, env, repeats: int, extra=(), jobs=(1,)) -> tuple[list, dict]:
    """Wall seconds of `fmatch match --pairs` processes on a warm cache (after one untimed run of
    all pairs, which fills it): ([T(first pair)] per repeat, {j: [T(all pairs) with --jobs j]}),
    the runs of each repeat interleaved; extra: more options for every run."""
    files = []
    for n in (1, len(pairs)):
        f = os.path.join(tmp, f"pairs{n}.txt")
        with open(f, "w") as fh:
            fh.writelines(f"{x} {y}\n" for x, y in pairs[:n])
        files.append(f)
    run = lambda f, j, d: timed(fm + ["match", "--pairs", f, "--out-dir", os.path.join(tmp, d), "-j", str(j), "-q"]
                                + list(extra), env)[0]
    run(files[1], 1, "batch-warmup")
    first, whole = [], {j: [] for j in jobs}
    for r in range(repeats):
        first.append(run(files[0], 1, f"b1-{r}"))
        for j in jobs:
            whole[j].append(run(files[1], j, f"bn{j}-{r}"))
    return first, whole


def per_pair(first: list, whole: list, pairs: int) -> float:
    """Median over repeats of (T(all pairs) - T(first pair)) / (pairs - 1): the cost of one more
    pair in a batch, without process start, imports and model load."""
    return statistics.median((tn - t1) / (pairs - 1) for t1, tn in zip(first, whole))


def batch_seconds_per_pair(fm, pairs, tmp, env, repeats: int, tta: str | None = "0") -> float:
    """per_pair of one process with --tta tta (None: the default), warm cache (batch_runs)."""
    first, whole = batch_runs(fm, pairs, tmp, env, repeats, [] if tta is None else ["--tta", tta])
    return per_pair(first, whole[1], len(pairs))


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


PEER_PAIRS = (("faust", "tr_reg_080", "tr_reg_085"), ("faust", "tr_reg_081", "tr_reg_090"),
              ("smal", "00028740_ferrari", "00057894_ferrari"), ("smal", "MaleLion800", "hippo_alpha"))


def peer_rows(urssm_dir: str, repeats: int, tmp: str, batch_shapes: int = 10) -> dict:
    """The default against URSSM (bench/urssm_peer.py: its released code and checkpoint, no
    refinement), each pair from scratch in a fresh process (fmatch with an empty spectral cache),
    median wall seconds over `repeats` runs, the runs of each repeat interleaved; then batch
    mode on every pair of `batch_shapes` FAUST_r test shapes (one process each, warm cache): the
    cost of one more pair with --jobs 1, (T(all) - T(first pair)) / (pairs - 1), and the
    whole batch's wall time with --jobs 1 against --jobs 2, the runs of each repeat interleaved."""
    from urssm_peer import urssm_commit, urssm_time

    data = os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data"))
    fm = [sys.executable, "-m", "fmatch_cli.cli"]
    rows = {}
    for dataset, na, nb in PEER_PAIRS:
        folder = os.path.join(data, {"faust": "FAUST_r", "smal": "SMAL_r"}[dataset], "off")
        a, b = os.path.join(folder, na + ".off"), os.path.join(folder, nb + ".off")
        times = {"URSSM": [], "fmatch default": [], "fmatch --tta 0": []}
        for r in range(repeats):
            times["URSSM"].append(urssm_time(a, b, urssm_dir, dataset))
            for label, extra in (("fmatch default", []), ("fmatch --tta 0", ["--tta", "0"])):
                env = dict(os.environ, FMATCH_CACHE=os.path.join(tmp, f"peer-{na}-{label[-1]}-{r}"))
                times[label].append(timed(fm + ["match", a, b, "-o", os.path.join(tmp, "p.txt"), "-q"] + extra, env)[0])
        med = {k: statistics.median(v) for k, v in times.items()}
        rows[f"{dataset} {na} -> {nb}"] = dict(med, ratio=med["fmatch default"] / med["URSSM"])
        print(f"{na} -> {nb}", json.dumps(rows[f'{dataset} {na} -> {nb}']), flush=True)
    shapes = [os.path.join(data, "FAUST_r", "off", f"tr_reg_{i:03d}.off") for i in range(80, 100, 20 // batch_shapes)]
    pairs = [(x, y) for i, x in enumerate(shapes) for y in shapes[i + 1:]]
    env = dict(os.environ, FMATCH_CACHE=os.path.join(tmp, "peer-batch"))
    timed(fm + ["preprocess"] + shapes + ["-q"], env)
    first, whole = batch_runs(fm, pairs, tmp, env, repeats, jobs=(1, 2))
    rows["batch"] = {"shapes": len(shapes), "pairs": len(pairs), "per_pair": per_pair(first, whole[1], len(pairs)),
                     "jobs 1": statistics.median(whole[1]), "jobs 2": statistics.median(whole[2])}
    rows["batch"]["scaling"] = rows["batch"]["jobs 1"] / rows["batch"]["jobs 2"]
    print("batch", json.dumps(rows["batch"]), flush=True)
    rows["urssm_commit"] = urssm_commit(urssm_dir)
    return rows


def write_peer_markdown(peer: dict) -> None:
    from accuracy import replace_section

    lines = ["## Speed against URSSM", "",
             "Whole-process wall seconds of one pair from scratch (a fresh process, an empty spectral cache; "
             "median of the runs), one thread, against URSSM's released code and checkpoint "
             f"(commit {str(peer.get('urssm_commit'))[:7]}; FAUST_r: faust_scape.pth, its faust.pth is not in the "
             "release snapshot; no test-time refinement), on one machine in one run:", "",
             f"    {peer['command']}", "",
             "| pair | URSSM | fmatch default | fmatch --tta 0 | default / URSSM |", "|---|---|---|---|---|"]
    for name, row in peer.items():
        if isinstance(row, dict) and "URSSM" in row:
            lines.append(f"| {name} | {row['URSSM']:.2f} | {row['fmatch default']:.2f} | {row['fmatch --tta 0']:.2f} "
                         f"| {row['ratio']:.2f} |")
    b = peer["batch"]
    n, shapes = b.get("pairs", 10), b.get("shapes", 5)
    lines += ["", f"Batch mode (`fmatch match --pairs`, warm cache), every pair of {shapes} FAUST_r test shapes "
              f"({n} pairs): {b['per_pair']:.2f} s per pair more in one process (the cost of one more pair, without "
              f"start-up); the {n} pairs take {b['jobs 1']:.1f} s with `--jobs 1` and {b['jobs 2']:.1f} s with "
              f"`--jobs 2` ({b['scaling']:.2f}x), whole processes. {peer['cpu']}, commit {peer['commit']}.", ""]
    replace_section(os.path.join(HERE, "..", "BENCHMARKS.md"), "Speed against URSSM", "\n".join(lines))


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--train-step-child":
        return train_step_seconds(sys.argv[2], sys.argv[3], int(sys.argv[4]))
    ap = argparse.ArgumentParser()
    ap.add_argument("--urssm", default=None, metavar="DIR",
                    help="only the comparison with URSSM's checkout DIR (bench/urssm_peer.py) and batch mode")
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
        write_markdown(results)
        return write_peer_markdown(results["peers"]) if "peers" in results else None
    argv = ["DIR" if i > 1 and sys.argv[i - 1] == "--urssm" else a for i, a in enumerate(sys.argv) if i]
    command = "python bench/speed.py " + " ".join(argv)  # URSSM's checkout: a path of this machine
    sys.path.insert(0, HERE)
    if args.urssm:
        from accuracy import cpu_name, git_commit

        with tempfile.TemporaryDirectory() as tmp:
            results["peers"] = dict(peer_rows(args.urssm, args.repeats, tmp), command=command, cpu=cpu_name(),
                                    commit=git_commit())
        os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
        with open(res_path, "w") as fh:
            json.dump(results, fh, indent=1)
        return write_peer_markdown(results["peers"])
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
    results = {k: v for k, v in results.items() if k != "peers"}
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
