"""The inference defaults re-checked on validation pairs of training shapes (docs/defaults.md).

    python experiments/validate_defaults.py [--data DIR] [--groups faust_train:faust,smal_train:smal]
        [--sections refine,partial]

refine: every pair's network features (no TTA) are computed once; the map is then made with the
defaults and with each alternative setting (feature weight, principal axes, ZoomOut schedule,
both-ways vs one-way refinement, transport-plan vs nearest ending), and each setting's mean
geodesic error x100 over the group's pairs is reported.
partial: FAUST_r training shapes cut by planes (the larger side kept, its largest connected
piece) into parts of several area fractions, each matched to another training shape treated as
partial and as full; and the area ratios of all full pairs of training shapes (different sizes of
people), which the 90% rule must not take for parts.
Writes experiments/results/defaults_validation.json and prints the tables.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
BENCH = os.path.join(HERE, "..", "bench")  # bench/accuracy.py's helpers, bench/val_pairs
sys.path.insert(0, os.path.join(HERE, "..", "src"))
sys.path.insert(0, BENCH)
sys.path.insert(0, HERE)

from accuracy import _orig_verts, ground_truth, val_pairs  # noqa: E402
from validate_tta import save, start  # noqa: E402

from fmatch_cli.evaluate import GeodesicDistances, geodesic_errors, surface_area  # noqa: E402
from fmatch_cli.fmaps.maps import to_original  # noqa: E402
from fmatch_cli.matching import Matcher, looks_partial, network_p2p  # noqa: E402
from fmatch_cli.io.mesh import _components, load_mesh  # noqa: E402

# name -> network_p2p options that differ from the defaults
SETTINGS = {
    "defaults (weight 6, 32 axes, 40 -> 200 step 80, both ways, transport plan)": {},
    "feature weight 0 (plain ZoomOut)": dict(feature_weight=0.0),
    "feature weight 3": dict(feature_weight=3.0),
    "feature weight 12": dict(feature_weight=12.0),
    "16 axes": dict(axes=16),
    "64 axes": dict(axes=64),
    "schedule 20 -> 200 step 60": dict(refine=20, step=60),
    "schedule 40 -> 200 step 40": dict(refine=40, step=40),
    "schedule 80 -> 200 step 120": dict(refine=80, step=120),
    "one way": dict(bijective=False),
    "both ways, nearest ending": dict(sinkhorn=False),
    "no refinement (feature nearest neighbours)": dict(refine=0),
}
CUT_FRACTIONS = (0.95, 0.85, 0.7, 0.55)
CUT_SHAPES = ((5, 21), (21, 38), (38, 54), (54, 71), (71, 5))  # (cut shape, full partner) of tr_reg_000-079


def _geo(cache, path):
    if path not in cache:
        mb = load_mesh(path)
        cache[path] = GeodesicDistances(_orig_verts(mb), mb.kept[mb.faces])
    return cache[path]


def refine_section(data, groups):
    import torch

    out = {}
    for group in groups:
        pairs_name, model = group.split(":")
        matcher, geo = Matcher(model, tta=0), {}
        errs = {name: [] for name in SETTINGS}
        for n, (a, b, ga, gb) in enumerate(val_pairs(data, os.path.join(BENCH, "val_pairs", pairs_name + ".txt"))):
            mesh_a, ops_a = matcher._shape(a)
            mesh_b, ops_b = matcher._shape(b)
            gta, gtb = ground_truth(load_mesh(a), b, ga, gb)
            with torch.no_grad():
                F_a, F_b = matcher.model.features(ops_a), matcher.model.features(ops_b)
                for name, opts in SETTINGS.items():
                    p2p = network_p2p(F_a, F_b, ops_a, ops_b, mesh_b.faces, faces_a=mesh_a.faces, **opts)[0]
                    p2p = to_original(p2p.cpu().numpy(), mesh_a, mesh_b)
                    errs[name].append(float(geodesic_errors(None, None, p2p, gta, gtb, geo=_geo(geo, b)).mean() * 100))
            print(f"  [{group}] {n + 1}: " + " ".join(f"{v[-1]:.2f}" for v in errs.values()), flush=True)
        out[group] = {name: dict(error=statistics.mean(v), per_pair=v) for name, v in errs.items()}
        for name, r in out[group].items():
            print(f"{group}  {r['error']:6.2f}  {name}", flush=True)
    return out


def plane_cut(verts, faces, normal, fraction):
    """(kept vertex indices, faces renumbered) of the part of a closed mesh on the positive side of
    a plane with the given normal, placed so that the larger part keeps about `fraction` of the
    area; the largest connected piece of it."""
    area = surface_area(verts, faces)
    centre = verts[faces].mean(1) @ normal                                    # (F,) face centre heights
    lo, hi = centre.min(), centre.max()
    for _ in range(40):                                                       # bisection on the offset
        mid = 0.5 * (lo + hi)
        part = faces[centre > mid]
        if surface_area(verts, part) > fraction * area:
            lo = mid
        else:
            hi = mid
    part = faces[centre > lo]
    used = np.unique(part)
    remap = np.full(len(verts), -1)
    remap[used] = np.arange(len(used))
    f = remap[part]
    _, labels = _components(len(used), f)
    big = np.bincount(labels).argmax()
    keep = labels == big
    f = f[keep[f[:, 0]]]
    used2 = np.unique(f)
    remap2 = np.full(len(used), -1)
    remap2[used2] = np.arange(len(used2))
    return used[used2], remap2[f]


def write_off(path, verts, faces):
    with open(path, "w") as fh:
        fh.write(f"OFF\n{len(verts)} {len(faces)} 0\n")
        fh.writelines(f"{x:.8f} {y:.8f} {z:.8f}\n" for x, y, z in verts)
        fh.writelines(f"3 {a} {b} {c}\n" for a, b, c in faces)


def partial_section(data, tta=0):
    root = os.path.join(data, "FAUST_r")
    off = lambda i: os.path.join(root, "off", f"tr_reg_{i:03d}.off")         # noqa: E731
    vts = lambda i: os.path.join(root, "corres", f"tr_reg_{i:03d}.vts")       # noqa: E731
    areas = []
    for i in range(80):
        m = load_mesh(off(i))
        areas.append(surface_area(m.vertices, m.faces))
    areas = np.array(areas)
    ratios = (areas[:, None] / areas[None, :])[~np.eye(80, dtype=bool)]
    full = dict(min_ratio=float(ratios.min()), below_0_9=float((ratios < 0.9).mean()),
                below_0_8=float((ratios < 0.8).mean()))
    print(f"full pairs of training shapes: area ratio min {full['min_ratio']:.3f}, "
          f"{100 * full['below_0_9']:.1f}% below 0.9, {100 * full['below_0_8']:.1f}% below 0.8", flush=True)
    matcher, geo, rows = Matcher("faust", tta=tta), {}, []
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        for ia, ib in CUT_SHAPES:
            mesh = load_mesh(off(ia))
            normal = rng.normal(size=3)
            normal /= np.linalg.norm(normal)
            gt_a, gt_b = ground_truth(mesh, off(ib), vts(ia), vts(ib))
            for frac in CUT_FRACTIONS:
                kept, faces = plane_cut(mesh.vertices, mesh.faces, normal, frac)
                path = os.path.join(tmp, f"cut_{ia}_{frac}.off")
                write_off(path, mesh.vertices[kept], faces)
                new = np.full(mesh.n_original, -1)
                new[mesh.kept[kept]] = np.arange(len(kept))                   # original vertex -> cut vertex
                sel = new[gt_a] >= 0
                row = dict(shape=ia, partner=ib, fraction=frac)
                for mode in (True, False):
                    res = matcher.match(path, off(ib), partial=mode)
                    e = geodesic_errors(None, None, res.p2p_ab, new[gt_a[sel]], gt_b[sel], geo=_geo(geo, off(ib)))
                    row["partial" if mode else "full"] = float(e.mean() * 100)
                row["area_ratio"] = float(surface_area(mesh.vertices[kept], faces) / areas[ib])
                row["detected"] = bool(looks_partial(load_mesh(path), row["area_ratio"]))  # what the 90% rule says
                rows.append(row)
                print(f"  cut tr_reg_{ia:03d} ({frac:.2f} of its area, ratio to B {row['area_ratio']:.2f}) -> "
                      f"tr_reg_{ib:03d}: as partial {row['partial']:.2f}, as full {row['full']:.2f}, "
                      f"detected as partial: {row['detected']}", flush=True)
    by_frac = {}
    for frac in CUT_FRACTIONS:
        sel = [r for r in rows if r["fraction"] == frac]
        by_frac[str(frac)] = dict(partial=statistics.mean(r["partial"] for r in sel),
                                  full=statistics.mean(r["full"] for r in sel),
                                  area_ratio=statistics.mean(r["area_ratio"] for r in sel))
        print(f"cut to {frac:.2f}: as partial {by_frac[str(frac)]['partial']:.2f}, "
              f"as full {by_frac[str(frac)]['full']:.2f}", flush=True)
    return dict(full_pairs=full, cuts=rows, by_fraction=by_frac)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--groups", default="faust_train:faust,smal_train:smal")
    ap.add_argument("--sections", default="refine,partial")
    ap.add_argument("--tta", default="0", help="partial: TTA of the cut pairs, 'auto' or a number of steps")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "defaults_validation.json"))
    args = ap.parse_args()
    results = start(args)
    sections = args.sections.split(",")
    if "refine" in sections:
        results["refine"] = refine_section(args.data, args.groups.split(","))
    if "partial" in sections:
        tta = args.tta if args.tta == "auto" else int(args.tta)
        results["partial" if tta == 0 else f"partial, TTA {tta}"] = partial_section(args.data, tta)
    save(args.out, results)
    print(markdown(results))


def markdown(results) -> str:
    """The tables of docs/defaults.md from the results."""
    lines = []
    if "refine" in results:
        groups = list(results["refine"])
        lines += ["| setting | " + " | ".join(groups) + " |", "|---|" + "---|" * len(groups)]
        for name in SETTINGS:
            lines.append(f"| {name} | " + " | ".join(f"{results['refine'][g][name]['error']:.2f}" for g in groups) + " |")
    for key in [k for k in results if k.startswith("partial")]:
        lines += ["", f"{key}:", "", "| kept area | area ratio to B | as partial | as full | taken as partial by the "
                  "90% rule |", "|---|---|---|---|---|"]
        for frac, r in results[key]["by_fraction"].items():
            cuts = [c for c in results[key]["cuts"] if str(c["fraction"]) == frac]
            lines.append(f"| {frac} | {r['area_ratio']:.2f} | {r['partial']:.2f} | {r['full']:.2f} | "
                         f"{sum(c['detected'] for c in cuts)} of {len(cuts)} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
