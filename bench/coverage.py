"""Coverage benchmark: how well `fmatch match` finds the region of B that a partial A covers.

    python bench/coverage.py --val  [--data DIR] [--pairs 8] [--factors 1.5,2,2.5,3,4]
    python bench/coverage.py --test [--data DIR]

Score: the mean of two area-weighted IoUs (of the region found from the predicted map with the
core found from the ground-truth map, which hits B densely, and of their complements), as in
segmentation; "all of B" scores about half of the true share. --val makes partial shapes from
FAUST_r training shapes (tr_reg_000-079): each cut by a random plane through it, the largest
piece with 50-80% of the area kept, matched to another training shape; it reports the mean
IoU of the core at each closing factor and of the grown region (how coverage's settings
were chosen). --test measures the SHREC'16
cuts and holes (each partial shape to its full shape) with the default factor, once.
Results go to bench/results/coverage.json.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "src"))
sys.path.insert(0, HERE)

from accuracy import git_commit  # noqa: E402
from fmatch_cli.matching.coverage import coverage_mask, region_iou, vertex_areas  # noqa: E402
from fmatch_cli.settings import DEFAULTS  # noqa: E402
from fmatch_cli.evaluate import raw_triangles  # noqa: E402
from fmatch_cli.io.map_files import baryc_to_vertices, read_baryc_gt, read_vertex_list  # noqa: E402
from fmatch_cli.matching import Matcher  # noqa: E402
from fmatch_cli.io.mesh import load_mesh  # noqa: E402
from fmatch_cli.train.partial_shapes import plane_cut  # noqa: E402


def write_off(path, verts, faces):
    with open(path, "w") as fh:
        fh.write(f"OFF\n{len(verts)} {len(faces)} 0\n")
        np.savetxt(fh, verts, fmt="%.9g")
        np.savetxt(fh, np.hstack([np.full((len(faces), 1), 3), faces]), fmt="%d")


def faust_cut_pairs(data, n_pairs, work, seed=0):
    """[(partial A path, full B path, gt hits on B)] from FAUST_r training shapes."""
    rng = np.random.default_rng(seed)
    root = os.path.join(data, "FAUST_r")
    out = []
    for i in range(n_pairs):
        x, y = rng.choice(80, size=2, replace=False)
        nx, ny = f"tr_reg_{x:03d}", f"tr_reg_{y:03d}"
        mx = load_mesh(os.path.join(root, "off", nx + ".off"))
        kept, faces = plane_cut(mx.vertices, mx.faces, rng)
        path = os.path.join(work, f"{nx}_cut{i}.off")
        write_off(path, mx.vertices[kept], faces)
        vx = read_vertex_list(os.path.join(root, "corres", nx + ".vts"))
        vy = read_vertex_list(os.path.join(root, "corres", ny + ".vts"))
        inside = np.isin(vx, mx.kept[kept])
        out.append((path, os.path.join(root, "off", ny + ".off"), vy[inside]))
    return out


def shrec_pairs(data, kind):
    out = []
    for p in sorted(glob.glob(os.path.join(data, "SHREC16", kind, "*.off"))):
        full = os.path.join(data, "SHREC16", "null", os.path.basename(p).split("_")[1] + ".off")
        ma = load_mesh(p)
        face, w = read_baryc_gt(p[:-4] + ".baryc_gt", ma.n_original)
        out.append((p, full, baryc_to_vertices(raw_triangles(full), face, w)))
    return out


def measure(matcher, pairs, factors, label):
    """{variant: mean IoU} over the pairs, for the core alone at each closing factor, the core
    grown to A's share of B's area (the default), and all of B (the trivial answer)."""
    from fmatch_cli.matching.partial import mesh_area

    ious = {}
    for n, (a, b, gt_hits) in enumerate(pairs):
        t = time.perf_counter()
        res = matcher.match(a, b, partial=True, coverage=False)
        mb = load_mesh(b)
        verts, faces = mb.vertices[mb.to_cleaned], mb.kept[mb.faces]   # B in its file's numbering
        areas = vertex_areas(verts, faces)
        truth = coverage_mask(gt_hits, verts, faces)
        share = mesh_area(load_mesh(a)) / mesh_area(mb)
        found = {f"core, factor {f}": coverage_mask(res.p2p_ab, verts, faces, factor=f) for f in factors}
        found["grown to A's area (default)"] = coverage_mask(res.p2p_ab, verts, faces, area_fraction=share)
        found["all of B"] = np.ones(len(verts), bool)
        for name, mask in found.items():  # the mean of the IoUs inside and outside
            ious.setdefault(name, []).append(0.5 * (region_iou(mask, truth, areas) + region_iou(~mask, ~truth, areas)))
        print(f"  [{label}] {n + 1}/{len(pairs)} {os.path.basename(a)}: IoU "
              + " ".join(f"{k}: {v[-1]:.3f};" for k, v in ious.items()) + f" ({time.perf_counter() - t:.1f} s)",
              flush=True)
    return {k: round(float(np.mean(v)), 4) for k, v in ious.items()}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--val", action="store_true", help="choose the factor on cut FAUST_r training shapes")
    ap.add_argument("--test", action="store_true", help="SHREC'16 cuts and holes with the default factor")
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--factors", default="1.5,2,2.5,3,4")
    ap.add_argument("--tta", type=int, default=0)
    ap.add_argument("--cache-dir", default=None)
    args = ap.parse_args()
    if not os.path.isdir(args.data):
        sys.exit(f"benchmark data not found at {args.data}: set FMATCH_DATA or --data")
    import torch

    torch.set_num_threads(1)
    matcher = Matcher(tta=args.tta, cache_dir=args.cache_dir)
    res_path = os.path.join(HERE, "results", "coverage.json")
    results = json.load(open(res_path)) if os.path.exists(res_path) else {}
    cmd = "python bench/coverage.py " + " ".join(sys.argv[1:])
    if args.val:
        factors = [float(x) for x in args.factors.split(",")]
        with tempfile.TemporaryDirectory() as work:
            iou = measure(matcher, faust_cut_pairs(args.data, args.pairs, work), factors, "val")
        results["validation (cut FAUST_r training shapes)"] = dict(pairs=args.pairs, iou=iou, command=cmd,
                                                                   commit=git_commit())
    if args.test:
        for kind in ("cuts", "holes"):
            pairs = shrec_pairs(args.data, kind)
            results[f"SHREC'16 {kind}"] = dict(pairs=len(pairs), iou=measure(matcher, pairs, [DEFAULTS.coverage.factor], kind),
                                               command=cmd, commit=git_commit())
    os.makedirs(os.path.dirname(res_path), exist_ok=True)
    with open(res_path + ".tmp", "w") as fh:
        json.dump(results, fh, indent=1)
    os.replace(res_path + ".tmp", res_path)
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
