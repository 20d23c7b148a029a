"""Canonical pose of a coordinate-input model: does the frame chosen by the pair loss find the
upright frame, and does the map depend on the files' axes?

    FMATCH_DATA=... python experiments/pose.py --model runs/smal_xyz.pt [--pairs bench/val_pairs/smal_train.txt]
        [--rotated]

For each pair (no TTA): the error with both shapes in their upright training frames
(pose.training_frame; the frames training used), with the frames chosen by the pair loss
(the default path, model_choice.pair_poses), whether the chosen frames have the upright ones'
up,
and with --rotated the error of `fmatch match` on copies of both shapes rotated, scaled and
moved at random. Results go to experiments/results/pose.json; a table is printed.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
BENCH = os.path.join(HERE, "..", "bench")  # bench/accuracy.py's helpers, bench/val_pairs
sys.path.insert(0, os.path.join(HERE, "..", "src"))
sys.path.insert(0, BENCH)
sys.path.insert(0, HERE)

from accuracy import cpu_name, ground_truth, val_pairs  # noqa: E402
from coverage import write_off  # noqa: E402
from fmatch_cli.evaluate import geodesic_errors  # noqa: E402
from fmatch_cli.fmaps.maps import to_original  # noqa: E402
from fmatch_cli.matching import Matcher, coord_weight_for, network_p2p  # noqa: E402
from fmatch_cli.io.mesh import load_mesh  # noqa: E402
from fmatch_cli.matching.model_choice import pair_poses  # noqa: E402
from fmatch_cli.geometry.pose import posed, training_frame  # noqa: E402
from fmatch_cli.geometry.rigid import random_rotation  # noqa: E402


def error(p2p_ab, a, b, ga, gb):
    mb = load_mesh(b)
    gta, gtb = ground_truth(load_mesh(a), b, ga, gb)
    return float(geodesic_errors(mb.vertices, mb.faces, p2p_ab, gta, gtb).mean() * 100)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--model", required=True)
    ap.add_argument("--pairs", default=os.path.join(BENCH, "val_pairs", "smal_train.txt"))
    ap.add_argument("--rotated", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    if not os.path.isdir(args.data):
        sys.exit(f"benchmark data not found at {args.data} (set FMATCH_DATA)")
    matcher = Matcher(args.model, tta=0)
    model = matcher.model
    coord = coord_weight_for(model, matcher.coord_weight)  # the coordinate prior, as in match
    rng = np.random.default_rng(args.seed)
    rows = []
    with torch.no_grad(), tempfile.TemporaryDirectory() as work:
        for a, b, ga, gb in val_pairs(args.data, args.pairs):
            mesh_a, _, ops_a, _ = matcher._shape(a)
            mesh_b, _, ops_b, _ = matcher._shape(b)
            up = [posed(o, training_frame(o.xyz, o.mass)) for o in (ops_a, ops_b)]
            row = dict(pair=f"{os.path.basename(a)} {os.path.basename(b)}")
            for name, (oa, ob) in (("upright", up), ("chosen", pair_poses({"m": model}, ops_a, ops_b)["m"][1:3])):
                p2p = network_p2p(model.features(oa), model.features(ob), oa, ob, mesh_b.faces, faces_a=mesh_a.faces,
                                  coord_weight=coord, deform=matcher.deform)[0]  # as fmatch match makes the map
                row[name] = error(to_original(p2p.numpy(), mesh_a, mesh_b), a, b, ga, gb)
                if name == "chosen":
                    # the same up (e_1, the y column) as the upright frames; e_0's sign is free
                    row["same_frames"] = bool(torch.allclose(oa.xyz[:, 1], up[0].xyz[:, 1]) and
                                              torch.allclose(ob.xyz[:, 1], up[1].xyz[:, 1]))
            if args.rotated:
                paths = []
                for p, tag in ((a, "a"), (b, "b")):
                    m = load_mesh(p)
                    q = os.path.join(work, tag + ".off")
                    write_off(q, m.vertices @ random_rotation(rng).T * rng.uniform(0.3, 3)
                              + rng.normal(size=3), m.faces)
                    paths.append(q)
                row["rotated"] = error(matcher.match(*paths).p2p_ab, a, b, ga, gb)
            rows.append(row)
            print(json.dumps(row), flush=True)
    keys = ["upright", "chosen"] + (["rotated"] if args.rotated else [])
    summary = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    summary.update(pairs=len(rows), same_frames=sum(r["same_frames"] for r in rows), cpu=cpu_name(),
                   model=args.model, pairs_file=os.path.basename(args.pairs))
    print("| pairs | " + " | ".join(keys) + " | chosen up = upright up |")
    print(f"| {len(rows)} | " + " | ".join(f"{summary[k]:.2f}" for k in keys) + f" | {summary['same_frames']} |")
    os.makedirs(os.path.join(HERE, "results"), exist_ok=True)
    with open(os.path.join(HERE, "results", "pose.json"), "w") as fh:
        json.dump(dict(summary=summary, rows=rows), fh, indent=1)


if __name__ == "__main__":
    main()
