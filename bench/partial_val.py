"""Partial-shape validation: partial shapes of *training* shapes matched to other training shapes.

    python bench/partial_val.py [--data DIR] [--sets faust,smal] [--pairs 6] [--model auto] [--tta 0]

For each validation pair (X, Y) of training shapes (FAUST_r: runs of bench/accuracy.py's
validation pairs, tr_reg_000-079; SMAL_r: train.txt), X is cut into a partial shape the way
`fmatch train --partial` makes them (partial_shapes.partial_shape: a plane cut, then geodesic
holes; --min-area as `fmatch train --partial-min-area`) and matched to the full Y with `Matcher.match(partial=True)`; the error is the mean
geodesic error x100 on Y over X's ground-truth points that the part keeps. This is where the
partial-shape settings are chosen; SHREC'16 (bench/accuracy.py --datasets shrec) is the test.
Results go to bench/results/partial_val.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "src"))
sys.path.insert(0, HERE)

from coverage import write_off  # noqa: E402
from fmatch_cli.evaluate import geodesic_errors  # noqa: E402
from fmatch_cli.io_maps import read_vertex_list  # noqa: E402
from fmatch_cli.match import Matcher  # noqa: E402
from fmatch_cli.mesh import load_mesh  # noqa: E402
from fmatch_cli.partial_shapes import partial_shape  # noqa: E402

SEED = 12345  # not the training pool's stream: other cuts than the ones trained on


def training_names(data, ds):
    if ds == "faust":
        return [f"tr_reg_{i:03d}" for i in range(80)]
    with open(os.path.join(data, "SMAL_r", "train.txt")) as fh:
        return [ln.strip() for ln in fh if ln.strip()]


def partial_pairs(data, ds, n_pairs, work, min_area=None):
    """[(kind, partial X path, full Y path, gt_a (on the part), gt_b (on Y))]: n_pairs pairs
    of distinct training shapes, each with one plane cut and one shape with holes of X."""
    root = os.path.join(data, "FAUST_r" if ds == "faust" else "SMAL_r")
    names = training_names(data, ds)
    rng = np.random.default_rng([SEED, len(ds)])
    out = []
    for i in range(n_pairs):
        x, y = (names[j] for j in rng.choice(len(names), size=2, replace=False))
        mx = load_mesh(os.path.join(root, "off", x + ".off"))
        vx = read_vertex_list(os.path.join(root, "corres", x + ".vts"))
        vy = read_vertex_list(os.path.join(root, "corres", y + ".vts"))
        for variant in (0, 1):
            kept, faces, kind = partial_shape(mx.vertices, mx.faces, rng, variant, min_area)
            path = os.path.join(work, f"{ds}_{x}_{kind}{i}.off")
            write_off(path, mx.vertices[kept], faces)
            pos = np.full(mx.n_original, -1)
            pos[mx.kept[kept]] = np.arange(len(kept))
            inside = pos[vx] >= 0
            out.append((kind, path, os.path.join(root, "off", y + ".off"), pos[vx][inside], vy[inside]))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--sets", default="faust,smal")
    ap.add_argument("--pairs", type=int, default=6)
    ap.add_argument("--model", default="auto")
    ap.add_argument("--tta", default="0")
    ap.add_argument("--refine", type=int, default=None, help="Matcher's refine [default: its default]")
    ap.add_argument("--label", default=None)
    ap.add_argument("--min-area", type=float, default=None,
                    help="smallest area share of a part, as fmatch train --partial-min-area [default: its default]")
    ap.add_argument("--coord-weight", type=float, default=None,
                    help="Matcher's coord_weight, the coordinate prior of canonical-pose models [default: its default]")
    ap.add_argument("--any-up", choices=("0", "1"), default=None,
                    help="Matcher's partial_any_up: every principal axis of a part as up [default: its default]")
    ap.add_argument("--deform", choices=("0", "1"), default=None,
                    help="Matcher's partial_deform: the deformation refinement for the parts too [default: its default]")
    args = ap.parse_args()
    if not os.path.isdir(args.data):
        sys.exit(f"benchmark data not found at {args.data}: set FMATCH_DATA or --data")
    tta = args.tta if args.tta == "auto" else int(args.tta)
    opts = {} if args.refine is None else dict(refine=args.refine)
    if args.coord_weight is not None:
        opts["coord_weight"] = args.coord_weight
    if args.any_up is not None:
        opts["partial_any_up"] = args.any_up == "1"
    if args.deform is not None:
        opts["partial_deform"] = args.deform == "1"
    matcher = Matcher(model=args.model, tta=tta, **opts)
    results = {}
    with tempfile.TemporaryDirectory() as work:
        for ds in args.sets.split(","):
            for kind, a, b, gt_a, gt_b in partial_pairs(args.data, ds, args.pairs, work, args.min_area):
                t = time.perf_counter()
                res = matcher.match(a, b, partial=True, coverage=False)
                mb = load_mesh(b)
                err = 100 * float(geodesic_errors(mb.vertices[mb.to_cleaned], mb.kept[mb.faces], res.p2p_ab,
                                                  gt_a, gt_b).mean())
                results.setdefault(f"{ds} {kind}", []).append(err)
                print(f"  {ds} {kind} {os.path.basename(a)} -> {os.path.basename(b)}: {err:.2f} "
                      f"(model {res.info.get('model')}, pose {res.info.get('pose')}, "
                      f"{time.perf_counter() - t:.1f} s)", flush=True)
    summary = {k: round(float(np.mean(v)), 3) for k, v in results.items()}
    label = args.label or (f"model {args.model}, TTA {args.tta}"
                           + ("" if args.min_area is None else f", min area {args.min_area:g}")
                           + ("" if args.any_up is None else f", any up {args.any_up}")
                           + ("" if args.deform is None else f", deform {args.deform}"))
    print(label, json.dumps(summary))
    out = os.path.join(HERE, "results", "partial_val.json")
    old = json.load(open(out)) if os.path.exists(out) else {}
    old[label] = dict(summary=summary, errors={k: [round(e, 3) for e in v] for k, v in results.items()})
    tmp = out + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(old, fh, indent=1)
    os.replace(tmp, out)


if __name__ == "__main__":
    main()
