"""How the training-free path's kept map is refined at full resolution (docs/axiomatic.md).

For every pair of a validation file (training shapes only), axiomatic.match_shapes keeps a start
as it ships (transport off, so its maps are the nearest neighbours of its C_ba); the kept map is
then given each final step below and the mean geodesic error x100 of its map A -> B recorded:

    plan         the transport plan of the kept C_ba (maps.sinkhorn_maps; the step before 0.7)
    nn_iters     5 full-resolution ZoomOut iterations at 200 (nearest neighbours), then the plan
    plan_iters   5 iterations at 200 whose maps are the plan's
    zoom K/S     Sinkhorn ZoomOut from the kept nearest-neighbour maps, as match_shapes runs it:
                 their functional map at K eigenfunctions grown to 200, S more at each size, the
                 maps at every size the plan's (maps.zoomout_both with transport_every; K 50, S 20
                 ships); eps E: the plan's entropy scale instead of maps.SINKHORN_EPS
    ground truth the plan of the least-squares C_ba of the true correspondence (a bound)

    python experiments/zoomout_final.py bench/val_pairs/faust_zoomout.txt bench/val_pairs/faust_zoomout_check.txt
    python experiments/zoomout_final.py --part 1/2 ...   # every 2nd pair from the 1st; --table joins the parts

Results: experiments/results/zoomout_final.json ({pair: {step: error, "seconds " + step: seconds}}).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
BENCH = os.path.join(HERE, "..", "bench")  # bench/accuracy.py's helpers, bench/val_pairs
sys.path.insert(0, os.path.join(HERE, "..", "src"))
sys.path.insert(0, BENCH)
sys.path.insert(0, HERE)

from accuracy import _orig_verts, _write_json, val_pairs  # noqa: E402

ZOOMS = ((20, 20, 0.3), (30, 20, 0.3), (50, 20, 0.3), (50, 20, 0.1), (50, 40, 0.3), (100, 20, 0.3),
         (50, 10, 0.3))
RESULTS = os.path.join(HERE, "results", "zoomout_final.json")


def zoom_name(k, s, eps):
    return f"zoom {k}/{s}" + ("" if eps == 0.3 else f", eps {eps}")


def measure(path_a, path_b, gt_a, gt_b, cache_dir=None) -> dict:
    import torch

    from fmatch_cli.fmaps import axiomatic as ax
    from fmatch_cli.fmaps import maps as M
    from fmatch_cli.evaluate import GeodesicDistances, geodesic_errors
    from fmatch_cli.io.map_files import read_vertex_list
    from fmatch_cli.spectral.preprocess import load_shape

    mesh_a, sa, _ = load_shape(path_a, 200, cache_dir)
    mesh_b, sb, _ = load_shape(path_b, 200, cache_dir)
    geo = GeodesicDistances(_orig_verts(mesh_b), mesh_b.kept[mesh_b.faces])
    gta, gtb = read_vertex_list(gt_a), read_vertex_list(gt_b)
    err = lambda p: float(geodesic_errors(None, None, np.asarray(p), gta, gtb, geo=geo).mean() * 100)
    t32 = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)
    ea, eb, ma, mb = t32(sa.evecs), t32(sb.evecs), t32(sa.mass), t32(sb.mass)
    eta, etb = t32(sa.evecs_trans), t32(sb.evecs_trans)
    plan = lambda C, eps=0.3: M.sinkhorn_maps(*M.spectral_points(C, ea, eb), ma, mb, eps_scale=eps)

    def fit(p_ab, p_ba, k=200):
        return 0.5 * (M.p2p_to_fmap(p_ab, eta[:k], eb[:, :k]) + M.p2p_to_fmap(p_ba, etb[:k], ea[:, :k]).T)

    t = time.perf_counter()
    nn_ab, nn_ba, C_ba, info = ax.match_shapes(sa, sb, transport=False)
    row = {"seconds starts": time.perf_counter() - t, "starts tried": len(info["starts"])}
    nn_ab, nn_ba, C_ba = torch.as_tensor(nn_ab), torch.as_tensor(nn_ba), t32(C_ba)
    steps = {}
    t = time.perf_counter()
    steps["plan"] = plan(C_ba)
    row["seconds plan"] = time.perf_counter() - t
    t = time.perf_counter()
    q = (nn_ab, nn_ba)
    for _ in range(5):
        q = M.nn_query_both(*M.spectral_points(fit(*q), ea, eb))
    steps["nn_iters"] = plan(fit(*q))
    row["seconds nn_iters"] = time.perf_counter() - t
    t = time.perf_counter()
    q = steps["plan"]
    for _ in range(5):
        q = plan(fit(*q))
    steps["plan_iters"] = q
    row["seconds plan_iters"] = time.perf_counter() - t
    for k, s, eps in ZOOMS:  # from the kept start's nearest-neighbour maps, as match_shapes
        t = time.perf_counter()
        if eps == M.SINKHORN_EPS:
            q = M.zoomout_both(nn_ab, nn_ba, ea, eb, eta, etb, k, 200, step=s, mass_a=ma, mass_b=mb,
                               transport_every=True)[:2]
        else:  # zoomout_both with another entropy for the plan
            q = (nn_ab, nn_ba)
            for kk in list(range(k, 200, s)) + [200]:
                q = plan(fit(*q, kk), eps)
        name = zoom_name(k, s, eps)
        steps[name] = q
        row["seconds " + name] = time.perf_counter() - t
    C_gt = t32(np.linalg.lstsq(sa.evecs[gta], sb.evecs[gtb], rcond=None)[0])
    steps["ground truth"] = plan(C_gt)
    row.update({name: err(p[0]) for name, p in steps.items()})
    return row


def table(res: dict) -> str:
    rows = list(res.values())
    base = np.array([r["plan"] for r in rows])
    good = base < 5
    names = ["plan", "nn_iters", "plan_iters"] + [zoom_name(*z) for z in ZOOMS] + ["ground truth"]
    out = [f"{len(rows)} pairs; {good.sum()} below 5 with the plan, {(~good).sum()} at 5 or above",
           "| final step | all | median | pairs below 5 | pairs at 5+ | worse by > 0.3 | s / pair |",
           "|---|---|---|---|---|---|---|"]
    for n in names:
        e = np.array([r[n] for r in rows])
        sec = np.mean([r.get("seconds " + n, np.nan) for r in rows])
        part = lambda x: f"{x.mean():.2f}" if len(x) else "-"
        out.append(f"| {n} | {e.mean():.2f} | {np.median(e):.2f} | {part(e[good])} | {part(e[~good])} | "
                   f"{int((e - base > 0.3).sum())} | {'-' if np.isnan(sec) else f'{sec:.1f}'} |")
    return "\n".join(out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("files", nargs="*")
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--part", default="1/1", help="I/N: every N-th pair from the I-th (1-based)")
    ap.add_argument("--table", action="store_true", help="print the table of the stored results only")
    ap.add_argument("--out", default=RESULTS, help="results file [experiments/results/zoomout_final.json]")
    args = ap.parse_args()
    if not os.path.isdir(args.data):
        sys.exit(f"no data at {args.data} (set --data or FMATCH_DATA)")
    res = json.load(open(args.out)) if os.path.exists(args.out) else {}
    if not args.table:
        import torch

        torch.set_num_threads(1)
        i, n = (int(x) for x in args.part.split("/"))
        pairs = [p for f in args.files for p in val_pairs(args.data, f)]
        for j, (a, b, ga, gb) in enumerate(pairs):
            key = f"{os.path.basename(a)[:-4]} {os.path.basename(b)[:-4]}"
            if j % n != i - 1 or key in res:
                continue
            row = measure(a, b, ga, gb, args.cache_dir)
            res = json.load(open(args.out)) if os.path.exists(args.out) else {}  # other parts may have written
            res[key] = row
            _write_json(args.out, res)
            print(key, f"plan {row['plan']:.2f}, zoom 50/20 {row['zoom 50/20']:.2f}", flush=True)
    print(table(res))


if __name__ == "__main__":
    main()
