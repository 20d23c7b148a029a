"""The deformation refinement's stages on validation pairs of training shapes: the mean geodesic
error (x100) of each schedule, no TTA, the coordinate prior on (as `fmatch match`).

    python experiments/deform_stages.py [--data DIR] [--groups smal_train:smal,smal_train_check:smal]
        [--schedules "off;20/64,60/128,200/256;..."] [--part I/N] [--out FILE]
    python experiments/deform_stages.py --summary A.json B.json ...

A group is PAIRS:MODEL, bench/val_pairs/PAIRS.txt matched with MODEL (a shipped model's name or
a checkpoint). A schedule is "off" or stages m/w separated by commas: the displacement low-passed
to m eigenfunctions, then the refinement run with coordinate weight w (match.network_p2p). Each
pair's features are computed once and every schedule maps from them. --part I/N takes every N-th
pair (one process each, each with its own --out). Writes experiments/results/deform_stages.json
(per pair errors and seconds) and prints each schedule's mean per group (docs/pose.md quotes it).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
import warnings

HERE = os.path.dirname(os.path.abspath(__file__))
BENCH = os.path.join(HERE, "..", "bench")  # bench/accuracy.py's helpers, bench/val_pairs
sys.path.insert(0, os.path.join(HERE, "..", "src"))
sys.path.insert(0, BENCH)
sys.path.insert(0, HERE)

from accuracy import _orig_verts, cpu_name, ground_truth, val_pairs  # noqa: E402
from validate_tta import save  # noqa: E402

SCHEDULES = ("off;30/64,100/128;30/128,100/256;20/64,60/128,200/256;20/64,60/128,200/512;"
             "20/32,60/64,200/128,200/256;30/64,100/128,200/256")


def parse_schedule(text: str) -> tuple:
    """'off' -> (); '20/64,60/128' -> ((20, 64.0), (60, 128.0))."""
    if text == "off":
        return ()
    return tuple((int(m), float(w)) for m, w in (st.split("/") for st in text.split(",")))


def measure(group: str, data: str, schedules: list[str], part: str | None) -> list[dict]:
    import torch

    from fmatch_cli.evaluate import GeodesicDistances, geodesic_errors
    from fmatch_cli.fmaps.maps import to_original
    from fmatch_cli.matching import Matcher, coord_weight_for, network_p2p, shard
    from fmatch_cli.io.mesh import load_mesh
    from fmatch_cli.matching.model_choice import choose_model

    pairs_name, model = group.split(":")
    pairs = shard(val_pairs(data, os.path.join(BENCH, "val_pairs", pairs_name + ".txt")), part)
    matcher = Matcher(model=model, tta=0)
    rows = []
    for a, b, ga, gb in pairs:
        mesh_a, _, ops_a, _ = matcher._shape(a)
        mesh_b, _, ops_b, _ = matcher._shape(b)
        name, _, ops_a, ops_b, _ = choose_model(matcher.models, ops_a, ops_b)
        net = matcher.models[name]
        coord = coord_weight_for(net, matcher.coord_weight)
        gta, gtb = ground_truth(load_mesh(a), b, ga, gb)
        mb = load_mesh(b)
        geo = GeodesicDistances(_orig_verts(mb), mb.kept[mb.faces])
        row = dict(pair=[os.path.basename(a), os.path.basename(b)], error={}, seconds={})
        with torch.no_grad():
            F_a, F_b = net.features(ops_a), net.features(ops_b)
            for sched in schedules:
                t = time.perf_counter()
                p2p = network_p2p(F_a, F_b, ops_a, ops_b, mesh_b.faces, faces_a=mesh_a.faces, coord_weight=coord,
                                  deform=parse_schedule(sched))[0]
                row["seconds"][sched] = time.perf_counter() - t
                p2p = to_original(p2p.cpu().numpy(), mesh_a, mesh_b)
                row["error"][sched] = float(geodesic_errors(None, None, p2p, gta, gtb, geo=geo).mean() * 100)
        rows.append(row)
        print(group, row["pair"], {s: round(e, 2) for s, e in row["error"].items()}, flush=True)
    return rows


def summary(results: dict) -> None:
    """Each schedule's mean error and median seconds per group, and over all groups."""
    groups = {g: rows for g, rows in results.items() if g != "cpu"}
    schedules = list(next(iter(groups.values()))[0]["error"])
    print(f"cpu: {results.get('cpu')}")
    print("schedule | " + " | ".join(f"{g} ({len(r)})" for g, r in groups.items()) + " | all | s / pair, median")
    for s in schedules:
        every = [r["error"][s] for rows in groups.values() for r in rows]
        means = [statistics.mean(r["error"][s] for r in rows) for rows in groups.values()]
        secs = statistics.median(r["seconds"][s] for rows in groups.values() for r in rows)
        print(f"{s} | " + " | ".join(f"{m:.3f}" for m in means) + f" | {statistics.mean(every):.3f} | {secs:.1f}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--groups", default="smal_train:smal,smal_train_check:smal")
    ap.add_argument("--schedules", default=SCHEDULES)
    ap.add_argument("--part", default=None)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "deform_stages.json"))
    ap.add_argument("--summary", nargs="+", default=None, help="result files (parts) to put together and print")
    args = ap.parse_args()
    if args.summary:
        merged = {}
        for path in args.summary:
            with open(path) as fh:
                for g, rows in json.load(fh).items():
                    merged[g] = rows if g == "cpu" else merged.get(g, []) + rows
        summary(merged)
        return
    if not os.path.isdir(args.data):
        sys.exit(f"benchmark data not found at {args.data}: set FMATCH_DATA or --data")
    import torch

    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    results = dict(cpu=cpu_name())
    for group in args.groups.split(","):
        results[group] = measure(group, args.data, args.schedules.split(";"), args.part)
        save(args.out, results)
    summary(results)


if __name__ == "__main__":
    main()
