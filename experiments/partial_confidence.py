"""Which residuals tell a good partial map from a wrong one? Candidates computed on the maps that
bench/posed_parts.py saved (--save-maps), with each part's true error, for fitting the partial
confidence (fmaps/confidence.py, partial_residuals) on one seed's set and checking it on another.

    python bench/posed_parts.py --seed 37038 --work W --save-maps --label "fit set"
    python experiments/partial_confidence.py --work W --label "fit set" --seed 37038 --out fit.json
    python experiments/partial_confidence.py --fit fit.json --check val.json [--use slanted,orientation]

Writes, for each part, its row of bench/posed_parts.py (error, set, kind, placement) and the
candidates (each 0 for an exact map, larger when worse):
- orthogonality, area, orientation: the full-shape residuals (fmaps/confidence.py);
- slanted: ||r C C^T - D||_F / sqrt(k), C (k, k) = Phi_a^T M_a Phi_b[p2p_ab], D the partial
  diagonal of r = the part's area ratio (a part's functional map is a slanted diagonal);
- excess: the share of A's area carried onto B beyond B's own area there (over r);
- distortion: the geodesic distortion of p2p_ab in B's frame (partial.map_distortions).
With --flips, each FAUST_r part's map is also composed with B's left/right symmetry (a mirrored
map, which only the orientation residual sees) and scored as another row; with --truth, the
ground-truth map and its mirror image too (near-exact maps, where a flip has no other sign).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "bench"))

from confidence import BAD_ERROR, fit_logistic, rule_counts  # noqa: E402
from accuracy import spearman  # noqa: E402
from posed_parts import _done_rows, file_numbering, part_error, posed_parts  # noqa: E402


def candidates(mesh_a, shape_a, mesh_b, shape_b, p2p_ab_file, area_ratio):
    """The candidate residuals of a part's map (file numbering, as bench/posed_parts.py saves)."""
    from fmatch_cli.fmaps.confidence import partial_residuals
    from fmatch_cli.matching.partial import map_distortions

    p2p = mesh_b.to_cleaned[np.asarray(p2p_ab_file)[mesh_a.kept]]   # cleaned A -> cleaned B
    res = partial_residuals(shape_a, shape_b, p2p, area_ratio)
    res["distortion"] = float(map_distortions(shape_a, shape_b, [p2p], partial=True)[0])
    return res


def mirrored(data, part, mesh_b, p2p_ab):
    """p2p_ab (file numbering) composed with B's left/right symmetry: each image to the mirror
    partner (.sym.vts) of B's nearest ground-truth vertex (FAUST_r)."""
    from scipy.spatial import cKDTree

    from fmatch_cli.io.map_files import read_vertex_list

    corres = os.path.join(data, "FAUST_r", "corres", part["y"])
    gt, sym = read_vertex_list(corres + ".vts"), read_vertex_list(corres + ".sym.vts")
    verts = file_numbering(mesh_b)[0]
    nearest = cKDTree(verts[gt]).query(verts)[1]
    return sym[nearest][p2p_ab]


def dense_truth(mesh_a, part):
    """(n_a,) file numbering: each vertex of the part to the partner on B of the part's nearest
    ground-truth vertex."""
    from scipy.spatial import cKDTree

    verts = file_numbering(mesh_a)[0]
    return part["gt_b"][cKDTree(verts[part["gt_a"]]).query(verts)[1]]


def design(rows, use):
    """(m, len(use) + 1): confidence.partial_features of the candidates in `use` (the others at
    their typical value, weight 0), then 1 for the animal model's maps (its offset)."""
    from fmatch_cli.fmaps.confidence import PARTIAL_NAMES, partial_features

    cols = [PARTIAL_NAMES.index(n) for n in use]
    X = [list(partial_features(r["candidates"])[cols]) + [float(r["model"].startswith("smal"))] for r in rows]
    return np.array(X)


def fit_and_check(fit_path, check_path, use, bad_weight):
    """Fit the logistic model on one set's candidates and print the rules on both sets."""
    fit_rows, check_rows = json.load(open(fit_path)), json.load(open(check_path))
    err_f = np.array([r["error"] for r in fit_rows])
    b, w = fit_logistic(design(fit_rows, use), err_f, len(use), bad_weight=bad_weight)
    print("intercept", round(b, 3), "weights", {n: round(float(x), 3) for n, x in zip(use + ["smal"], w)})
    for name, rows in (("fit", fit_rows), ("check", check_rows)):
        err = np.array([r["error"] for r in rows])
        conf = 1 / (1 + np.exp(-(b + design(rows, use) @ w)))
        order = np.argsort(conf)
        print(f"{name}: Spearman(confidence, error) {spearman(list(conf), list(err)):.3f}; {rule_counts(err, conf)}")
        for i in order[::-1][:6]:
            print(f"   {rows[i]['name']}: confidence {conf[i]:.3f}, error {err[i]:.2f}")
        bad = [i for i in range(len(err)) if err[i] > BAD_ERROR and conf[i] >= 0.3]
        for i in bad:
            print(f"   wrong at >= 0.3: {rows[i]['name']}: confidence {conf[i]:.3f}, error {err[i]:.2f}")
    return b, w


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--work")
    ap.add_argument("--label")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--pairs", type=int, default=16)
    ap.add_argument("--out")
    ap.add_argument("--truth", action="store_true",
                    help="also each FAUST_r part's ground-truth map (dense: nearest ground-truth point) and its mirror")
    ap.add_argument("--flips", action="store_true",
                    help="also each FAUST_r part's map composed with B's left/right symmetry (a flipped map)")
    ap.add_argument("--fit", help="candidates (--out of one set) to fit the logistic model on")
    ap.add_argument("--check", help="candidates of another set, to check the fit's rules on")
    ap.add_argument("--use", default="slanted,excess,orientation,distortion")
    ap.add_argument("--bad-weight", type=float, default=1.0)
    args = ap.parse_args()
    if args.fit:
        fit_and_check(args.fit, args.check, args.use.split(","), args.bad_weight)
        return
    from fmatch_cli.spectral.preprocess import load_shape

    parts = {p["name"]: p for p in posed_parts(args.data, args.pairs, args.work, seed=args.seed)}
    rows = _done_rows(os.path.join(args.work, f"rows-{args.label}.jsonl".replace(os.sep, "_")))
    out = []
    for name, row in rows.items():
        path = os.path.join(args.work, "maps", args.label, name + ".npy")
        if not os.path.exists(path):
            continue
        part = parts[name]
        mesh_a, shape_a, _ = load_shape(part["a"])
        mesh_b, shape_b, _ = load_shape(part["b"])
        p2p = np.load(path, allow_pickle=False)
        rows_here = [dict(row, candidates=candidates(mesh_a, shape_a, mesh_b, shape_b, p2p, row["area_ratio"]))]
        maps = {}
        if args.flips and part["set"] == "faust":
            maps["_flipped"] = mirrored(args.data, part, mesh_b, p2p)
        if args.truth and part["set"] == "faust":
            maps["_truth"] = truth = dense_truth(mesh_a, part)
            maps["_truth_flipped"] = mirrored(args.data, part, mesh_b, truth)
        for suffix, p2p_other in maps.items():
            rows_here.append(dict(row, name=name + suffix, error=part_error(mesh_b, p2p_other, part),
                                  candidates=candidates(mesh_a, shape_a, mesh_b, shape_b, p2p_other,
                                                        row["area_ratio"])))
        for r in rows_here:
            out.append(r)
            print(r["name"], r["error"], {k: round(v, 4) for k, v in r["candidates"].items()}, flush=True)
    with open(args.out + ".tmp", "w") as fh:
        json.dump(out, fh, indent=1)
    os.replace(args.out + ".tmp", args.out)


if __name__ == "__main__":
    main()
