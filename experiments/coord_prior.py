"""The coordinate prior's weight on validation pairs of training shapes: the error of the map
(no TTA) for each --coord-weight, per pair.

    python experiments/coord_prior.py [--data DIR] [--groups smal_heldout:runs/smal24.best.pt,smal_train:smal]
        [--weights 0,0.5,1,1.5,2,4,8] [--part I/N] [--out experiments/results/coord_prior.json]

A group is PAIRS:MODEL as in experiments/validate_tta.py: bench/val_pairs/PAIRS.txt matched with MODEL
(a shipped model's name or a checkpoint; a coordinate-input one, as the prior is for those).
Features are computed once per pair, in the frames the model chooses; each weight then makes
the map with the default refinement (match.network_p2p). --part I/N takes every N-th pair (one
process each, each with its own --out); --summary A.json B.json ... prints their means together.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import warnings

HERE = os.path.dirname(os.path.abspath(__file__))
BENCH = os.path.join(HERE, "..", "bench")  # bench/accuracy.py's helpers, bench/val_pairs
sys.path.insert(0, os.path.join(HERE, "..", "src"))
sys.path.insert(0, BENCH)
sys.path.insert(0, HERE)

from accuracy import _orig_verts, ground_truth, val_pairs  # noqa: E402

from fmatch_cli.evaluate import GeodesicDistances, geodesic_errors  # noqa: E402
from fmatch_cli.fmaps.maps import to_original  # noqa: E402
from fmatch_cli.matching import Matcher, map_confidence, network_p2p, shard  # noqa: E402
from fmatch_cli.io.mesh import load_mesh  # noqa: E402
from fmatch_cli.matching.model_choice import choose_model  # noqa: E402


def pair_errors(matcher, a, b, ga, gb, weights, geo) -> dict:
    """{weight: (error x100, confidence)} of one pair."""
    import torch

    mesh_a, shape_a, ops_a, _ = matcher._shape(a)
    mesh_b, shape_b, ops_b, _ = matcher._shape(b)
    name, _, ops_a, ops_b, _ = choose_model(matcher.models, ops_a, ops_b)
    gta, gtb = ground_truth(load_mesh(a), b, ga, gb)
    with torch.no_grad():
        F_a, F_b = matcher.models[name].features(ops_a), matcher.models[name].features(ops_b)
    out = {}
    for w in weights:
        with torch.no_grad():
            p2p, _, p2p_ba = network_p2p(F_a, F_b, ops_a, ops_b, mesh_b.faces, faces_a=mesh_a.faces, coord_weight=w)
        p2p = p2p.cpu().numpy()
        conf = map_confidence(shape_a, shape_b, p2p, p2p_ba.cpu().numpy())["confidence"]
        err = float(geodesic_errors(None, None, to_original(p2p, mesh_a, mesh_b), gta, gtb, geo=geo).mean() * 100)
        out[str(w)] = (round(err, 4), conf)
    return out


def summary(results):
    for group, rows in results.items():
        weights = list(rows[0]["by_weight"]) if rows else []
        print(f"{group} ({len(rows)} pairs)")
        for w in weights:
            errs = [r["by_weight"][w][0] for r in rows]
            print(f"  weight {w:>4}: mean {statistics.mean(errs):6.2f}  median {statistics.median(errs):6.2f}  "
                  f"max {max(errs):6.2f}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--groups", default="smal_heldout:runs/smal24.best.pt,smal_train:smal")
    ap.add_argument("--weights", default="0,0.5,1,1.5,2,4,8")
    ap.add_argument("--part", default=None, help="I/N: every N-th pair, from the I-th")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "coord_prior.json"))
    ap.add_argument("--summary", nargs="+", default=None, help="JSON files to summarise together")
    args = ap.parse_args()
    if args.summary:
        merged = {}
        for path in args.summary:
            with open(path) as fh:
                for g, rows in json.load(fh).items():
                    merged.setdefault(g, []).extend(rows)
        summary(merged)
        return
    if not os.path.isdir(args.data):
        sys.exit(f"benchmark data not found at {args.data}: set FMATCH_DATA or --data")
    import torch

    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    weights = [float(w) for w in args.weights.split(",")]
    results, geo = {}, {}
    for group in args.groups.split(","):
        pairs_name, model = group.split(":")
        matcher = Matcher(model, tta=0)
        rows = []
        pairs = shard(val_pairs(args.data, os.path.join(BENCH, "val_pairs", pairs_name + ".txt")), args.part)
        for n, (a, b, ga, gb) in enumerate(pairs):
            if b not in geo:
                mb = load_mesh(b)
                geo[b] = GeodesicDistances(_orig_verts(mb), mb.kept[mb.faces])
            by_weight = pair_errors(matcher, a, b, ga, gb, weights, geo[b])
            rows.append(dict(pair=[os.path.basename(a), os.path.basename(b)], by_weight=by_weight))
            print(f"  [{group}] {n + 1}/{len(pairs)} {rows[-1]['pair'][0]} {rows[-1]['pair'][1]}: " +
                  " ".join(f"{w}:{e:.2f}" for w, (e, _) in by_weight.items()), flush=True)
        results[group] = rows
        os.makedirs(os.path.dirname(args.out), exist_ok=True)
        with open(args.out + ".tmp", "w") as fh:
            json.dump(results, fh, indent=1)
        os.replace(args.out + ".tmp", args.out)
    summary(results)


if __name__ == "__main__":
    main()
