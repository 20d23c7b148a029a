"""Stage profile of the default: where `fmatch match` spends a pair's time.

    python bench/stages.py [--repeats 3] [--pairs faust,smal,smal_doubtful,cc0_13k] [--warm]
    python bench/stages.py --markdown-only   # rewrite the "Stages" section of BENCHMARKS.md

Each run is the real `fmatch match A B -o OUT --json` in a fresh process with an empty spectral
cache (--warm: preprocessed first), one BLAS thread; the table gives the median over --repeats
runs of each pipeline stage's seconds (the `seconds` of `--json`, docs/cli.md) and of the
whole process's wall time (start-up, imports and model loading included). Pairs: FAUST_r
tr_reg_080 -> tr_reg_085 (~5k, confident), SMAL_r 00028740_ferrari -> 00057894_ferrari (~5k,
confident), SMAL_r MaleLion800 -> hippo_alpha (~5k, a doubtful map that adapts) and the CC0
MakeHuman body rest -> run (13k, examples/meshes/full). Results: bench/results/stages.json.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from accuracy import cpu_name, git_commit, replace_section  # noqa: E402

STAGES = ("load", "detect_partial", "choose_model", "features", "network_map", "place_part", "reverse_map",
          "confidence", "adapt", "coverage")


LABELS = {"faust": "FAUST_r tr_reg_080 to tr_reg_085 (5k)", "smal": "SMAL_r 00028740_ferrari to 00057894_ferrari (5k)",
          "smal_doubtful": "SMAL_r MaleLion800 to hippo_alpha (5k, doubtful)",
          "cc0_13k": "CC0 body, rest to run (13k)"}


def pair_paths(data: str) -> dict:
    """{name: (A, B)} of the profiled pairs whose files exist."""
    off = lambda ds, n: os.path.join(data, ds, "off", n + ".off")
    full = os.path.join(HERE, "..", "examples", "meshes", "full")
    pairs = {"faust": (off("FAUST_r", "tr_reg_080"), off("FAUST_r", "tr_reg_085")),
             "smal": (off("SMAL_r", "00028740_ferrari"), off("SMAL_r", "00057894_ferrari")),
             "smal_doubtful": (off("SMAL_r", "MaleLion800"), off("SMAL_r", "hippo_alpha")),
             "cc0_13k": (os.path.join(full, "human_rest.obj"), os.path.join(full, "human_run01.obj"))}
    return {n: p for n, p in pairs.items() if all(os.path.exists(x) for x in p)}


def profile(a: str, b: str, repeats: int, warm: bool, tmp: str) -> dict:
    """Median seconds of each stage, of the pipeline's total and of the process, over repeats."""
    runs = []
    for r in range(repeats):
        cache = os.path.join(tmp, f"cache-{r}-{time.monotonic_ns()}")
        env = dict(os.environ, FMATCH_CACHE=cache, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
        fm = [sys.executable, "-m", "fmatch_cli"]
        if warm:
            subprocess.run(fm + ["preprocess", a, b, "-q"], env=env, check=True, capture_output=True)
        t = time.perf_counter()
        out = subprocess.run(fm + ["match", a, b, "-o", os.path.join(tmp, "m.txt"), "--json", "-q"], env=env,
                             capture_output=True, text=True)
        wall = time.perf_counter() - t
        if out.returncode != 0:
            raise RuntimeError(f"{a} -> {b}: {out.stderr.strip()[-300:]}")
        info = json.loads(out.stdout)
        runs.append(dict(info["seconds"], process=wall, tta_steps=info.get("tta_steps", 0), model=info["model"]))
    row = {k: statistics.median(r.get(k, 0.0) for r in runs) for k in (*STAGES, "total", "process")}
    row.update(model=runs[0]["model"], tta_steps=runs[0]["tta_steps"], repeats=repeats)
    return row


def write_markdown(results: dict):
    lines = ["## Stages", "",
             "Where the default `fmatch match A B` spends a pair's time: the median seconds of each pipeline "
             "stage (`--json`'s `seconds`) and of the whole process (start-up, imports and model loading "
             "included), each run a fresh process" + (" with an empty spectral cache" if not
                                                     results.get("warm") else " with the spectra cached") + ".",
             "", "    " + results.get("command", "python bench/stages.py"), ""]
    rows = {k: v for k, v in results.items() if isinstance(v, dict)}
    shown = [s for s in STAGES if any(r.get(s, 0) >= 0.005 for r in rows.values())]
    lines.append("| pair | model | " + " | ".join(shown) + " | pipeline | process |")
    lines.append("|---|---|" + "---|" * (len(shown) + 2))
    for name, r in rows.items():
        model = r["model"] + (f", {r['tta_steps']} TTA steps" if r.get("tta_steps") else "")
        lines.append(f"| {LABELS.get(name, name)} | {model} | " + " | ".join(f"{r[s]:.2f}" for s in shown)
                     + f" | {r['total']:.2f} | {r['process']:.2f} |")
    lines += ["", f"{results.get('cpu', 'CPU not recorded')}, commit {results.get('commit')}, median of "
              f"{next(iter(rows.values()))['repeats'] if rows else '-'} runs. Stages under 0.005 s everywhere are "
              "left out.", ""]
    replace_section(os.path.join(HERE, "..", "BENCHMARKS.md"), "Stages", "\n".join(lines))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--pairs", default="faust,smal,smal_doubtful,cc0_13k")
    ap.add_argument("--warm", action="store_true", help="preprocess both shapes first (the cache hit's time)")
    ap.add_argument("--markdown-only", action="store_true")
    args = ap.parse_args()
    path = os.path.join(HERE, "results", "stages.json")
    if args.markdown_only:
        with open(path) as fh:
            return write_markdown(json.load(fh))
    found = pair_paths(args.data)
    wanted = [p for p in args.pairs.split(",") if p]
    missing = [p for p in wanted if p not in found]
    if missing:
        print(f"skipped (files not found; benchmark data in FMATCH_DATA or --data): {', '.join(missing)}")
    results = dict(command="python bench/stages.py " + " ".join(sys.argv[1:]), cpu=cpu_name(), commit=git_commit(),
                   warm=args.warm)
    with tempfile.TemporaryDirectory() as tmp:
        for name in wanted:
            if name in found:
                results[name] = profile(*found[name], args.repeats, args.warm, tmp)
                print(name, json.dumps(results[name]), flush=True)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + ".tmp", "w") as fh:
        json.dump(results, fh, indent=1)
    os.replace(path + ".tmp", path)
    write_markdown(results)


if __name__ == "__main__":
    main()
