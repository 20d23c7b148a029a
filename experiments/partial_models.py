"""Each posed part of bench/posed_parts.py matched by its partial-shape model and by the full-shape
model it was fine-tuned from (faust_partial / faust, smal_partial / smal), no TTA: errors,
partial confidences and seconds, and the mean of picking the map of higher confidence. For a
canonical-pose model, also the frames it chose (pose.best_pose's (i, j) of pose.CANDIDATES) and
the upright ones: the candidates whose up is nearest the file's +y (training shapes are upright).

    FMATCH_DATA=... python experiments/partial_models.py faust|smal [--seed 37037] --work W [--out FILE]
        [--models M1 M2]

--models: two other models (shipped names or checkpoint paths) in place of the partial and the
full one. Rows go to experiments/results/partial_models.json under "DATASET SEED" (with
--models, "DATASET SEED M1 M2", by file stems).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [os.path.join(HERE, "..", "src"), os.path.join(HERE, "..", "bench")]

import numpy as np  # noqa: E402

import posed_parts as pp  # noqa: E402
from accuracy import _write_json  # noqa: E402
from fmatch_cli.geometry.pose import CANDIDATES, principal_frames  # noqa: E402
from fmatch_cli.io.mesh import load_mesh  # noqa: E402
from fmatch_cli.matching import Matcher  # noqa: E402
from fmatch_cli.matching import model_choice  # noqa: E402

FRAMES = {}


def recording_best_pose(model, ops_a, ops_b, loss_fn, any_up_a=False, with_features=False):
    """pose.best_pose, and into FRAMES the frames it chose and the upright ones."""
    out = BEST_POSE(model, ops_a, ops_b, loss_fn, any_up_a, with_features)
    up = [int(np.argmax([float(R[1, 1]) for R in principal_frames(o.xyz, o.mass, CANDIDATES)])) for o in (ops_a, ops_b)]
    FRAMES.update(chosen=list(out[3]), upright=up)
    return out


BEST_POSE, model_choice.best_pose = model_choice.best_pose, recording_best_pose

MODELS = dict(faust=("faust_partial", "faust"), smal=("smal_partial", "smal"))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset", choices=sorted(MODELS))
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--seed", type=int, default=pp.SEED)
    ap.add_argument("--work", required=True, help="folder for the part files and a spectral cache")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "partial_models.json"))
    ap.add_argument("--models", nargs=2, default=None, metavar="MODEL", help="two models in place of the defaults")
    args = ap.parse_args()
    os.makedirs(args.work, exist_ok=True)
    parts = pp.posed_parts(args.data, 16, args.work, sets=(args.dataset,), seed=args.seed)
    names = tuple(args.models) if args.models else MODELS[args.dataset]
    matchers = {m: Matcher(model=m, tta=0, cache_dir=os.path.join(args.work, "cache")) for m in names}
    rows = []
    for p in parts:
        row = dict(name=p["name"], kind=p["kind"], target=p["target"])
        for m in names:
            t = time.perf_counter()
            FRAMES.clear()
            res = matchers[m].match(p["a"], p["b"])
            row[m] = dict(error=pp.part_error(load_mesh(p["b"]), res.p2p_ab, p), confidence=res.info["confidence"],
                          seconds=round(time.perf_counter() - t, 1), **FRAMES)
        rows.append(row)
        print(json.dumps(row), flush=True)
    err = {m: np.array([r[m]["error"] for r in rows]) for m in names}
    conf = {m: np.array([r[m]["confidence"] for r in rows]) for m in names}
    picked = np.where(conf[names[1]] > conf[names[0]], err[names[1]], err[names[0]])
    summary = {m: round(float(err[m].mean()), 2) for m in names}
    summary.update(picked_by_confidence=round(float(picked.mean()), 2),
                   better_of_two=round(float(np.minimum(*err.values()).mean()), 2))
    for kind in ("cut", "holes"):
        k = np.array([r["kind"] == kind for r in rows])
        summary[kind] = {m: round(float(err[m][k].mean()), 2) for m in names}
    framed = [r[names[0]] for r in rows if "chosen" in r[names[0]]]
    if framed:
        upright = [d["error"] for d in framed if d["chosen"] == d["upright"]]
        summary.update(upright_frames=f"{len(upright)} of {len(framed)}",
                       error_upright_frames=round(float(np.mean(upright)), 2) if upright else None)
    print(json.dumps(summary))
    results = json.load(open(args.out)) if os.path.exists(args.out) else {}
    stems = " ".join(os.path.splitext(os.path.basename(m))[0] for m in names) if args.models else ""
    results[f"{args.dataset} {args.seed} {stems}".strip()] = dict(summary=summary, rows=rows)
    _write_json(args.out, results)


if __name__ == "__main__":
    main()
