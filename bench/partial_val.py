"""Partial-shape validation: partial shapes of *training* shapes matched to other training shapes.

    python bench/partial_val.py [--data DIR] [--sets faust,smal] [--pairs 6] [--model auto] [--tta 0] [--repeats 1]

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

from accuracy import cpu_name, git_commit  # noqa: E402
from coverage import write_off  # noqa: E402
from fmatch_cli.evaluate import geodesic_errors  # noqa: E402
from fmatch_cli.io.map_files import read_vertex_list  # noqa: E402
from fmatch_cli.matching import Matcher  # noqa: E402
from fmatch_cli.settings import DEFAULTS, parse_assignments, with_values  # noqa: E402
from fmatch_cli.io.mesh import load_mesh  # noqa: E402
from fmatch_cli.train.partial_shapes import partial_shape  # noqa: E402
from fmatch_cli.geometry.rigid import random_rotation  # noqa: E402

SEED = 12345  # not the training pool's stream: other cuts than the ones trained on


def training_names(data, ds):
    if ds == "faust":
        return [f"tr_reg_{i:03d}" for i in range(80)]
    with open(os.path.join(data, "SMAL_r", "train.txt")) as fh:
        return [ln.strip() for ln in fh if ln.strip()]


def partial_pairs(data, ds, n_pairs, work, min_area=None, target="other", rotate=False):
    """[(kind, partial X path, full Y path, gt_a (on the part), gt_b (on Y))]: n_pairs pairs
    of distinct training shapes, each with one plane cut and one shape with holes of X.
    target: Y another training shape ("other"), X itself in its own pose ("same", as half of
    SHREC'16's parts are cut from their full shape), or another pose of X's subject ("subject",
    FAUST_r's people; another shape for SMAL_r). rotate: the part's file is turned and moved at
    random (a scan in its own frame)."""
    root = os.path.join(data, "FAUST_r" if ds == "faust" else "SMAL_r")
    names = training_names(data, ds)
    rng = np.random.default_rng([SEED, len(ds)])
    turn = np.random.default_rng([SEED, len(ds), 1])
    out = []
    for i in range(n_pairs):
        x, y = (names[j] for j in rng.choice(len(names), size=2, replace=False))
        if target == "same":
            y = x
        elif target == "subject" and ds == "faust":
            j = int(x[-3:])
            y = f"tr_reg_{10 * (j // 10) + (j % 10 + 1 + int(turn.integers(9))) % 10:03d}"
        mx = load_mesh(os.path.join(root, "off", x + ".off"))
        vx = read_vertex_list(os.path.join(root, "corres", x + ".vts"))
        vy = read_vertex_list(os.path.join(root, "corres", y + ".vts"))
        for variant in (0, 1):
            kept, faces, kind = partial_shape(mx.vertices, mx.faces, rng, variant, min_area)
            path = os.path.join(work, f"{ds}_{x}_{kind}{i}.off")
            verts = mx.vertices[kept]
            if rotate:
                verts = verts @ random_rotation(turn).T + turn.normal(size=3)
            write_off(path, verts, faces)
            pos = np.full(mx.n_original, -1)
            pos[mx.kept[kept]] = np.arange(len(kept))
            inside = pos[vx] >= 0
            out.append((kind, path, os.path.join(root, "off", y + ".off"), pos[vx][inside], vy[inside]))
    return out


def replay_rigid(results, thresholds, base="model auto, TTA 0, min area 0.2"):
    """{target: [mean error per threshold]} and the means over every part: each part's error with
    the rigid registration always used (--rigid 1e9, whose rows record the residuals) where its
    residual is below the threshold, else without it (--rigid 0), for the targets both were run on
    ("subject": FAUST_r only, SMAL_r's being the "other" pairs)."""
    targets = {"same, rotated": ", target same, rotated", "other": "", "subject": ", target subject"}
    out, every = {}, [[] for _ in thresholds]
    for name, tag in targets.items():
        on, off = results.get(f"{base}{tag}, rigid 1e+09"), results.get(f"{base}{tag}, rigid 0")
        if not on or not off:
            continue
        keys = [k for k in on["errors"] if name != "subject" or k.startswith("faust")]
        out[name] = []
        for j, th in enumerate(thresholds):
            vals = [e if r["residual"] < th else b for k in keys
                    for r, e, b in zip(on["rigid"][k], on["errors"][k], off["errors"][k])]
            out[name].append(float(np.mean(vals)))
            every[j] += vals
    out["all"] = [float(np.mean(v)) for v in every]
    return out


# this script's flags as the settings keys they set (settings.py)
FLAG_SETTINGS = {"refine": ("refine.start", int), "coord_weight": ("pose.coord_weight", float),
                 "any_up": ("pose.partial_any_up", lambda v: v == "1"), "deform": ("pose.partial_deform", lambda v: v == "1"),
                 "rigid_weight": ("partial.rigid_weight", float), "anchored": ("partial.anchored", lambda v: v == "1"),
                 "spread": ("partial.anchored_spread", int), "positions": ("partial.anchored_positions", int),
                 "rigid_positions": ("partial.rigid_positions", int)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--sets", default="faust,smal")
    ap.add_argument("--pairs", type=int, default=6)
    ap.add_argument("--model", default="auto")
    ap.add_argument("--method", choices=("network", "zoomout"), default="network")
    ap.add_argument("--tta", default="0")
    ap.add_argument("--refine", type=int, default=None, help="refine.start [default: its default]")
    ap.add_argument("--label", default=None)
    ap.add_argument("--min-area", type=float, default=None,
                    help="smallest area share of a part, as fmatch train --partial-min-area [default: its default]")
    ap.add_argument("--coord-weight", type=float, default=None,
                    help="pose.coord_weight, the coordinate prior of canonical-pose models [default: its default]")
    ap.add_argument("--any-up", choices=("0", "1"), default=None,
                    help="pose.partial_any_up: every principal axis of a part as up [default: its default]")
    ap.add_argument("--deform", choices=("0", "1"), default=None,
                    help="pose.partial_deform: the deformation refinement for the parts too [default: its default]")
    ap.add_argument("--target", choices=("other", "same", "subject"), default="other",
                    help="the full shape a part is matched to: another training shape, its own, or "
                         "another pose of its subject (partial_pairs)")
    ap.add_argument("--rotate", action="store_true", help="each part's file turned and moved at random")
    ap.add_argument("--rigid", type=float, default=None,
                    help="partial.rigid_residual: the rigid registration's trust threshold, 0 off (partial.rigid=false) [default: its default]")
    ap.add_argument("--rigid-weight", type=float, default=None, help="partial.rigid_weight [default: its default]")
    ap.add_argument("--anchored", choices=("0", "1"), default=None,
                    help="partial.anchored: the anchored map of a part the registration does not place "
                         "[default: its default]")
    ap.add_argument("--spread", type=int, default=None,
                    help="partial.anchored_spread: anchors of the anchored map's second pass, 0 none [default: its default]")
    ap.add_argument("--positions", type=int, default=None,
                    help="partial.anchored_positions: places over B the piece's fit is searched again from, 0 none "
                         "[default: its default]")
    ap.add_argument("--rigid-positions", type=int, default=None,
                    help="partial.rigid_positions: places over B the rigid registration also starts from, 0 none "
                         "[default: its default]")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="any setting, as fmatch match --set (repeatable; after the flags above)")
    ap.add_argument("--repeats", type=int, default=1,
                    help="match each part this many times; the seconds reported are the median")
    ap.add_argument("--replay-rigid", default=None, metavar="T1,T2,...",
                    help="print the mean error per trust threshold of the rigid registration, replayed on the "
                         "--rigid 1e9 and --rigid 0 rows of partial_val.json (replay_rigid); nothing is matched")
    args = ap.parse_args()
    if args.replay_rigid:
        ths = [float(x) for x in args.replay_rigid.split(",")]
        with open(os.path.join(HERE, "results", "partial_val.json")) as fh:
            table = replay_rigid(json.load(fh), ths)
        print("threshold " + " ".join(f"{t:>7g}" for t in ths))
        for name, vals in table.items():
            print(f"{name:>9} " + " ".join(f"{v:7.2f}" for v in vals))
        return
    if not os.path.isdir(args.data):
        sys.exit(f"benchmark data not found at {args.data}: set FMATCH_DATA or --data")
    tta = args.tta if args.tta == "auto" else int(args.tta)
    values = {key: conv(getattr(args, flag)) for flag, (key, conv) in FLAG_SETTINGS.items()
              if getattr(args, flag) is not None}
    if args.rigid is not None:  # a trust threshold; 0 turns the registration off
        values.update({"partial.rigid": False} if args.rigid == 0 else {"partial.rigid_residual": args.rigid})
    values.update(parse_assignments(args.set))
    settings = with_values(DEFAULTS, values)
    if args.method == "zoomout":
        matcher = Matcher(method="zoomout", settings=settings)
    else:
        matcher = Matcher(model=args.model, tta=tta, settings=settings)
    results, rigid, seconds = {}, {}, {}
    with tempfile.TemporaryDirectory() as work:
        for ds in args.sets.split(","):
            for kind, a, b, gt_a, gt_b in partial_pairs(args.data, ds, args.pairs, work, args.min_area,
                                                        args.target, args.rotate):
                times = []
                for _ in range(max(1, args.repeats)):
                    t = time.perf_counter()
                    res = matcher.match(a, b, partial=True, coverage=False)
                    times.append(time.perf_counter() - t)
                mb = load_mesh(b)
                err = 100 * float(geodesic_errors(mb.vertices[mb.to_cleaned], mb.kept[mb.faces], res.p2p_ab,
                                                  gt_a, gt_b).mean())
                results.setdefault(f"{ds} {kind}", []).append(err)
                rigid.setdefault(f"{ds} {kind}", []).append(dict(res.info.get("rigid") or {},
                                                                 anchored=res.info.get("anchored"),
                                                                 tta_steps=res.info.get("tta_steps"),
                                                                 tta_stop=res.info.get("tta_stop"),
                                                                 tta_distortions=[res.info.get(k) for k in (
                                                                     "tta_distortion_first", "tta_distortion")],
                                                                 tta_kept=res.info.get("tta_kept")))
                seconds.setdefault(f"{ds} {kind}", []).append(round(float(np.median(times)), 2))
                print(f"  {ds} {kind} {os.path.basename(a)} -> {os.path.basename(b)}: {err:.2f} "
                      f"(model {res.info.get('model')}, pose {res.info.get('pose')}, rigid {res.info.get('rigid')}, "
                      f"anchored {res.info.get('anchored')}, "
                      f"TTA {res.info.get('tta_steps')} {res.info.get('tta_stop')}, "
                      f"{np.median(times):.1f} s)", flush=True)
    summary = {k: round(float(np.mean(v)), 3) for k, v in results.items()}
    label = args.label or ((f"model {args.model}, TTA {args.tta}" if args.method == "network" else "zoomout")
                           + ("" if args.min_area is None else f", min area {args.min_area:g}")
                           + ("" if args.any_up is None else f", any up {args.any_up}")
                           + ("" if args.deform is None else f", deform {args.deform}")
                           + ("" if args.target == "other" else f", target {args.target}")
                           + (", rotated" if args.rotate else "")
                           + ("" if args.rigid is None else f", rigid {args.rigid:g}")
                           + ("" if args.rigid_weight is None else f", rigid weight {args.rigid_weight:g}")
                           + ("" if args.anchored is None else f", anchored {args.anchored}")
                           + ("" if args.spread is None else f", spread {args.spread}")
                           + ("" if args.positions is None else f", positions {args.positions}")
                           + ("" if args.rigid_positions is None else f", rigid positions {args.rigid_positions}"))
    print(label, json.dumps(summary))
    out = os.path.join(HERE, "results", "partial_val.json")
    old = json.load(open(out)) if os.path.exists(out) else {}
    old[label] = dict(summary=summary, errors={k: [round(e, 3) for e in v] for k, v in results.items()},
                      rigid=rigid, seconds=seconds, cpu=cpu_name(), commit=git_commit(),
                      command="python bench/partial_val.py " + " ".join(sys.argv[1:]))
    tmp = out + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(old, fh, indent=1)
    os.replace(tmp, out)


if __name__ == "__main__":
    main()
