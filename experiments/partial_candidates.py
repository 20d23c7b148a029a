"""The maps a partial A could be given, each with its error and the residuals a rule can read.

    python experiments/partial_candidates.py [--data DIR] [--sets faust,smal] [--pairs 6] [--min-area 0.2]
        [--target other|same|subject] [--rotate] [--part I/N] [--out FILE]
    python experiments/partial_candidates.py --replay FILE [FILE ...]

    python experiments/partial_candidates.py --target subject --sets faust --truth --part 1/2  # and 2/2, then --replay

For each validation part of bench/partial_val.py (parts of training shapes), the default matcher
runs as shipped (no TTA) and, besides its answer, these maps of the part are recorded: the
network's map, the rigid registration's nearest-vertex map (its residual), and the anchored map
(anchors.anchored_map) from each of the PLACEMENTS best distinct placements of the registration
trimmed to half of A, smoothed and not. Each gets its mean geodesic error x100, its geodesic
distortion and its orientation residual, so that rules choosing among them can be replayed
(--replay) without matching again. Validation only: the parts are cut from training shapes.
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
BENCH = os.path.join(HERE, "..", "bench")  # bench/accuracy.py's helpers, bench/val_pairs
sys.path.insert(0, os.path.join(HERE, "..", "src"))
sys.path.insert(0, BENCH)
sys.path.insert(0, HERE)

from partial_val import partial_pairs  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from fmatch_cli.fmaps import confidence  # noqa: E402
from fmatch_cli import matching as match_mod  # noqa: E402
from fmatch_cli.geometry.graphs import edge_graph  # noqa: E402
from fmatch_cli.matching.anchors import anchored_map, distortion_of  # noqa: E402
from fmatch_cli.evaluate import geodesic_errors  # noqa: E402
from fmatch_cli.fmaps.maps import to_original  # noqa: E402
from fmatch_cli.io.mesh import load_mesh  # noqa: E402
from fmatch_cli.geometry.rigid import (consensus_fit, fit_from, normals_of, register_part, surviving_starts,  # noqa: E402
                              vertex_spacing)

PLACEMENTS = 4
WIDE_ROUNDS = ((200, 10, 24), (400, 20, 12), (2000, 50, 12))


def placements(X_a, X_b, starts, keep, share, count=PLACEMENTS):
    """The `count` best distinct rigid fits (RigidFit) of the trimmed registration: the rounds of
    rigid.register_part with more fits kept, then fits whose motions differ by under 15 degrees
    and 3 vertex spacings merged into the better."""
    tree_b = cKDTree(X_b)
    normals_b, spacing = normals_of(X_b, tree_b), vertex_spacing(X_b, tree_b)
    order = np.random.default_rng(0).permutation(len(X_a))  # as register_part's
    R, t, names = surviving_starts(starts, X_a, tree_b, normals_b, order, WIDE_ROUNDS, keep, share)
    fits, c = [], X_a.mean(0)
    for i in range(len(R)):
        dup = False
        for f in fits:
            angle = np.degrees(np.arccos(np.clip((np.trace(f.R.T @ R[i]) - 1) / 2, -1, 1)))
            if angle < 15 and np.linalg.norm(f.apply(c) - (R[i] @ c + t[i])) < 3 * spacing:
                dup = True
                break
        if dup:
            continue
        fits.append(fit_from(R[i], t[i], names[i], X_a, tree_b, spacing, share))
        if len(fits) == count:
            break
    return fits


class Probe(match_mod.Matcher):
    """The default Matcher, recording the candidate maps of each partial A (cleaned vertices)."""

    def _shape(self, path):
        out = super()._shape(path)
        self.meshes = (getattr(self, "meshes", ())[-1:] + (out[0],))
        return out

    def _rigid_rematch(self, F_a, F_b, *args):
        self.features = (F_a.cpu().numpy(), F_b.cpu().numpy())
        return super()._rigid_rematch(F_a, F_b, *args)

    def _placed(self, shape_a, shape_b, p2p_ab, info):
        out = super()._placed(shape_a, shape_b, p2p_ab, info)
        X_a, X_b = match_mod.file_frame_of(shape_a, shape_b), shape_b.vertices.astype(np.float64)
        self.geometry = dict(X_a=X_a, faces_a=np.asarray(shape_a.faces), X_b=X_b, faces_b=np.asarray(shape_b.faces),
                             p2p_net=np.asarray(p2p_ab))
        starts = match_mod.map_starts(X_a, X_b, p2p_ab, shape_a.mass)
        turns = match_mod.turn_starts(X_a, X_b, p2p_ab)
        G_a, G_b = edge_graph(X_a, shape_a.faces), edge_graph(X_b, shape_b.faces)
        distortion_ab = distortion_of(X_a, G_a, G_b)

        def judged(p2p, **extra):
            turned = confidence.orientation(X_a, shape_a.faces, X_b, shape_b.faces, p2p)
            return dict(extra, p2p=np.asarray(p2p), distortion=distortion_ab(p2p),
                        orientation=turned)

        cands = {"network": judged(p2p_ab)}
        truth = getattr(self, "truth", None)
        if truth is not None:  # the trimmed registration started from the ground truth's own motion
            R, t = consensus_fit(X_a[truth[0]], X_b[truth[1]], np.random.default_rng(0), trials=2000, inlier=0.05)
            f = register_part(X_a, X_b, {"truth": (R, t)}, keep=match_mod.ANCHORED_KEEP,
                              share=match_mod.ANCHORED_SHARE)
            cands["truth"] = judged(anchored_map(X_a, f, G_a, G_b)[0], residual=f.residual)
        fit = register_part(X_a, X_b, starts, more=(turns,), enough=match_mod.RIGID_ENOUGH)
        cands["rigid"] = judged(fit.nearest, residual=fit.residual)
        for i, f in enumerate(placements(X_a, X_b, dict(starts, **turns), match_mod.ANCHORED_KEEP,
                                         match_mod.ANCHORED_SHARE)):
            p2p, about = anchored_map(X_a, f, G_a, G_b)
            cands[f"anchored{i}"] = judged(p2p, residual=f.residual, piece=about["piece"])
            cands[f"smoothed{i}"] = judged(self._smoothed(p2p, shape_a, shape_b))
        self.candidates = cands
        return out


def run(args):
    probe = Probe(tta=0)
    rows = []
    with tempfile.TemporaryDirectory() as work:
        pairs = [(ds, p) for ds in args.sets.split(",")
                 for p in partial_pairs(args.data, ds, args.pairs, work, args.min_area, args.target, args.rotate)]
        i, n = (int(x) for x in args.part.split("/"))
        for j, (ds, (kind, a, b, gt_a, gt_b)) in enumerate(pairs):
            if j % n != i - 1:
                continue
            t = time.perf_counter()
            probe.candidates = {}
            ma, mb = load_mesh(a), load_mesh(b)
            inv_b = np.full(mb.n_original, -1)
            inv_b[mb.kept] = np.arange(len(mb.kept))
            probe.truth = (ma.to_cleaned[gt_a], inv_b[gt_b]) if args.truth else None
            res = probe.match(a, b, partial=True, coverage=False)
            mesh_a, mesh_b = probe.meshes

            def error(p2p_orig):
                return 100 * float(geodesic_errors(mb.vertices[mb.to_cleaned], mb.kept[mb.faces], p2p_orig,
                                                   gt_a, gt_b).mean())

            row = dict(set=ds, kind=kind, part=os.path.basename(a), full=os.path.basename(b),
                       default=error(res.p2p_ab), rigid_info=res.info.get("rigid"),
                       anchored_info=res.info.get("anchored"), candidates={})
            for name, c in probe.candidates.items():
                p2p = c.pop("p2p")
                row["candidates"][name] = dict({k: (None if v is None else round(float(v), 4))
                                                for k, v in c.items()}, error=round(error(to_original(
                                                    p2p, mesh_a, mesh_b)), 3))
            rows.append(row)
            if args.dump:
                os.makedirs(args.dump, exist_ok=True)
                F_a, F_b = probe.features
                np.savez(os.path.join(args.dump, f"{ds}_{row['part'][:-4]}.npz"), **probe.geometry, F_a=F_a, F_b=F_b,
                         to_cleaned_a=mesh_a.to_cleaned, kept_b=mesh_b.kept, gt_a=gt_a, gt_b=gt_b,
                         verts_err=mb.vertices[mb.to_cleaned], faces_err=mb.kept[mb.faces])
            print(f"{ds} {kind} {row['part']} -> {row['full']}: default {row['default']:.2f}; " + ", ".join(
                f"{k} {v['error']:.1f} (d {v['distortion']:.3f}, o {v['orientation']})"
                for k, v in row["candidates"].items()) + f" [{time.perf_counter() - t:.0f} s]", flush=True)
    tmp = args.out + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(dict(target=args.target, rotate=args.rotate, rows=rows), fh, indent=1)
    os.replace(tmp, args.out)


def replay(files):
    """Per target: the mean error of the default, of each candidate, of the first-placed anchored
    map kept by the shipped rule (distortion and orientation, smoothed) and of the best of the
    placements (what a perfect choice among them would give)."""
    groups = {}
    for f in files:
        with open(f) as fh:
            d = json.load(fh)
        groups.setdefault(d["target"] + (", rotated" if d["rotate"] else ""), []).extend(d["rows"])

    def rule(r):
        c, rig = r["candidates"], r["candidates"]["rigid"]
        if rig["residual"] < match_mod.PARTIAL_RIGID or "anchored0" not in c:
            return r["default"]
        a, net = c["anchored0"], c["network"]
        ok = a["distortion"] < match_mod.ANCHORED_DISTORTION * net["distortion"] and \
            (a["orientation"] is None or a["orientation"] < match_mod.ANCHORED_ORIENTATION)
        return c["smoothed0"]["error"] if ok else net["error"]

    for name, rows in groups.items():
        cols = {"default": [r["default"] for r in rows], "wider search, shipped rule": [rule(r) for r in rows],
                "best placement": [min(v["error"] for k, v in r["candidates"].items() if k.startswith("smoothed"))
                                   for r in rows if "smoothed0" in r["candidates"]]}
        for key in ("network", "rigid", "anchored0", "smoothed0", "truth"):
            vals = [r["candidates"][key]["error"] for r in rows if key in r["candidates"]]
            if vals:
                cols[key] = vals
        print(f"{name} ({len(rows)} parts): " + ", ".join(f"{k} {np.mean(v):.2f}" + ("" if len(v) == len(rows)
                                                                                    else f" ({len(v)})")
                                                          for k, v in cols.items()))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--sets", default="faust,smal")
    ap.add_argument("--pairs", type=int, default=6)
    ap.add_argument("--min-area", type=float, default=0.2)
    ap.add_argument("--target", choices=("other", "same", "subject"), default="other")
    ap.add_argument("--rotate", action="store_true")
    ap.add_argument("--part", default="1/1", help="I/N: every N-th part from the I-th, for parallel processes")
    ap.add_argument("--out", default=None)
    ap.add_argument("--truth", action="store_true",
                    help="also the anchored map from the trimmed registration started at the ground truth's motion "
                         "(the placement the search should find)")
    ap.add_argument("--replay", nargs="+", default=None, metavar="FILE",
                    help="print, per target, the mean error of each candidate and of choices among them; nothing is matched")
    ap.add_argument("--dump", default=None, help="a folder for each part's geometry, network map and features (.npz)")
    args = ap.parse_args()
    if args.replay:
        replay(args.replay)
        return
    if not os.path.isdir(args.data):
        sys.exit(f"benchmark data not found at {args.data}: set FMATCH_DATA or --data")
    args.out = args.out or os.path.join(HERE, "results", f"candidates_{args.target}{'_rot' if args.rotate else ''}"
                                        f"_{args.part.replace('/', 'of')}.json")
    run(args)


if __name__ == "__main__":
    main()
