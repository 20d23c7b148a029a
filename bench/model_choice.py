"""Automatic model choice: which shipped model `--model auto` picks, per data set.

    python bench/model_choice.py [--data DIR] [--sets val,test] [--max-pairs N]

For each pair: every installed shipped model's unsupervised loss (model_choice.pair_losses,
no TTA) and the model with the lowest. Validation pairs are made of training shapes (FAUST_r
tr_reg_000-079, SMAL_r train.txt; 12 evenly spaced pairs each), which is where the rule was
chosen; test pairs are every FAUST_r and SMAL_r test pair and every SHREC'16 partial shape
with its full shape (humans: david, michael, victoria; the others are animals and a centaur).
Results go to bench/results/model_choice.json; a table is printed.
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "src"))
sys.path.insert(0, HERE)

from accuracy import cpu_name, dataset_pairs, git_commit, subset  # noqa: E402
from fmatch_cli.matching import Matcher  # noqa: E402
from fmatch_cli.matching.pipeline import PairState, choose_model, detect_partial, load  # noqa: E402

HUMANS = ("david", "michael", "victoria")


def validation_pairs(data, n=12):
    faust = [os.path.join(data, "FAUST_r", "off", f"tr_reg_{i:03d}.off") for i in range(80)]
    with open(os.path.join(data, "SMAL_r", "train.txt")) as fh:
        smal = [os.path.join(data, "SMAL_r", "off", ln.strip() + ".off") for ln in fh if ln.strip()]
    out = {}
    for name, shapes in (("FAUST_r validation (training shapes)", faust), ("SMAL_r validation (training shapes)", smal)):
        pairs = [(shapes[i], shapes[j]) for i in range(len(shapes)) for j in range(i + 1, len(shapes))]
        out[name] = subset(pairs, n)
    return out


def test_pairs(data, max_pairs):
    out = {}
    for ds, label in (("faust", "FAUST_r test"), ("smal", "SMAL_r test"), ("shrec_cuts", "SHREC'16 cuts"),
                      ("shrec_holes", "SHREC'16 holes")):
        out[label] = [(a, b) for a, b, _, _ in subset(dataset_pairs(data, ds), max_pairs)]
    return out


def choices(matcher, pairs, label):
    rows = []
    for n, (a, b) in enumerate(pairs):
        t = time.perf_counter()
        state = PairState(a, b)
        for stage in (load, detect_partial):
            state = stage(state, matcher)
        t0 = time.perf_counter()
        state = choose_model(state, matcher)  # the pipeline's own stage
        name, losses = state.model_name, state.info.get("model_losses")
        rows.append(dict(a=os.path.basename(a), b=os.path.basename(b), chosen=name, losses=losses,
                         seconds=time.perf_counter() - t0))
        print(f"  [{label}] {n + 1}/{len(pairs)} {rows[-1]['a']} -> {rows[-1]['b']}: {name} {losses} "
              f"({time.perf_counter() - t:.1f} s)", flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--sets", default="val,test")
    ap.add_argument("--max-pairs", type=int, default=10 ** 9, help="evenly spaced subset of each test set")
    ap.add_argument("--cache-dir", default=None)
    args = ap.parse_args()
    if not os.path.isdir(args.data):
        sys.exit(f"benchmark data not found at {args.data}: set FMATCH_DATA or --data")
    import torch

    torch.set_num_threads(1)
    matcher = Matcher("auto", tta=0, cache_dir=args.cache_dir)
    groups = {}
    if "val" in args.sets:
        groups.update(validation_pairs(args.data))
    if "test" in args.sets:
        groups.update(test_pairs(args.data, args.max_pairs))
    res_path = os.path.join(HERE, "results", "model_choice.json")
    results = json.load(open(res_path)) if os.path.exists(res_path) else {}
    cmd = "python bench/model_choice.py " + " ".join(sys.argv[1:])
    for label, pairs in groups.items():
        rows = choices(matcher, pairs, label)
        count = collections.Counter(r["chosen"] for r in rows)
        if label.startswith("SHREC"):  # per class kind: humans should get faust
            count = collections.Counter(
                ("human " if any(h in r["a"] for h in HUMANS) else "other ") + r["chosen"] for r in rows)
        results[label] = dict(pairs=len(rows), chosen=dict(count), median_seconds=float(np.median(
            [r["seconds"] for r in rows])), command=cmd, cpu=cpu_name(), commit=git_commit(), per_pair=rows)
    os.makedirs(os.path.dirname(res_path), exist_ok=True)
    with open(res_path + ".tmp", "w") as fh:
        json.dump(results, fh, indent=1)
    os.replace(res_path + ".tmp", res_path)
    print("| pairs | n | chosen | s / pair (choice) |\n|---|---|---|---|")
    for label, r in results.items():
        print(f"| {label} | {r['pairs']} | {', '.join(f'{k} {v}' for k, v in sorted(r['chosen'].items()))} | "
              f"{r['median_seconds']:.2f} |")


if __name__ == "__main__":
    main()
