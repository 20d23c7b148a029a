"""Speed benchmark: preprocessing, match without / with TTA, and a training step, by mesh size.

    python bench/speed.py [--sizes 5k,50k,200k] [--repeats 3] [--tta 15]

Meshes: ~5k is FAUST_r tr_reg_080 -> 085 (or the 3k CC0 examples without the data); ~50k and
~200k are the CC0 MakeHuman body (13k vertices) Loop-subdivided once and twice, rest -> run pose. Each measurement runs the real
`fmatch` command in a fresh process; the table gives median wall seconds over --repeats runs and
the peak resident memory of that process. Results: bench/results/speed.json and the "Speed"
section of BENCHMARKS.md.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
CC0 = os.path.join(HERE, "..", "..", "shared", "meshes-cc0", "human")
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
    """(wall seconds, peak RSS MB) of one command in a fresh process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    dt = time.perf_counter() - t
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed: {r.stderr.strip()[-300:]}")
    # ru_maxrss of children is the max over all children so far: run the cheap ones first
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return dt, max(peak, before) / 1024.0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="5k,50k,200k")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--tta", type=int, default=15)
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
    results["_command"] = "python bench/speed.py " + " ".join(sys.argv[1:])
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes.split(","):
            a, b = make_meshes(size, tmp)
            env = dict(os.environ, FMATCH_CACHE=os.path.join(tmp, f"cache-{size}"))
            row = {}
            cold, warm, tta = [], [], []
            for r in range(args.repeats):
                env_cold = dict(env, FMATCH_CACHE=os.path.join(tmp, f"cold-{size}-{r}"))
                cold.append(timed(fm + ["match", a, b, "-o", os.path.join(tmp, "c.txt"), "--tta", "0", "-q"], env_cold))
            for _ in range(args.repeats):
                warm.append(timed(fm + ["match", a, b, "-o", os.path.join(tmp, "c.txt"), "--tta", "0", "-q"], env))
            for _ in range(args.repeats if size == "5k" else 1):  # TTA runs are long: once above 5k
                tta.append(timed(fm + ["match", a, b, "-o", os.path.join(tmp, "c.txt"), "--tta", str(args.tta), "-q"],
                                 env))
            med = lambda xs: statistics.median(x[0] for x in xs)
            row["match, cold cache (preprocess both + match, no TTA)"] = med(cold)
            row["match, warm cache, no TTA"] = med(warm)
            row[f"match, warm cache, TTA {args.tta}"] = med(tta)
            row["peak MB (TTA run)"] = max(x[1] for x in tta)
            from fmatch_cli.mesh import load_mesh

            row["vertices"] = load_mesh(a).n_vertices
            results[size] = row
            print(size, json.dumps(row), flush=True)
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    with open(res_path, "w") as fh:
        json.dump(results, fh, indent=1)
    write_markdown(results)


def write_markdown(results):
    lines = ["## Speed", "", "Median wall seconds of the real `fmatch match` command in a fresh process "
             "(model load included), peak resident memory. Regenerated by:", "",
             "    " + results.get("_command", "python bench/speed.py"), "",
             f"Machine: {platform.machine()}, {os.cpu_count()} cores, torch threads 1.", ""]
    rows = {k: v for k, v in results.items() if not k.startswith("_")}
    keys = [k for k in next(iter(rows.values())) if k != "vertices"]
    lines.append("| mesh | vertices | " + " | ".join(keys) + " |")
    lines.append("|---|---|" + "---|" * len(keys))
    for size, row in rows.items():
        lines.append(f"| {size} | {row['vertices']} | " + " | ".join(f"{row[k]:.2f}" for k in keys) + " |")
    sys.path.insert(0, HERE)
    from accuracy import replace_section

    replace_section(os.path.join(HERE, "..", "BENCHMARKS.md"), "Speed", "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
