"""Whether the deformation refinement helps a WKS-input model (the human model) too: A placed on B
rigidly by the network map (weighted Procrustes), then the deformation stages of pose.deform_stages.

    FMATCH_DATA=... python experiments/wks_deform.py bench/val_pairs/faust_zoomout.txt [...] [--part I/N]

Per pair: the default network map's error (no TTA) and the error after the stages; the means.
Rows are added to experiments/results/wks_deform.json under the --stages text (--out another file).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [os.path.join(HERE, "..", "src"), os.path.join(HERE, "..", "bench")]

import numpy as np  # noqa: E402
import torch  # noqa: E402

from accuracy import _write_json, val_pairs  # noqa: E402
from fmatch_cli.geometry.rigid import kabsch  # noqa: E402
from fmatch_cli.evaluate import GeodesicDistances, geodesic_errors  # noqa: E402
from fmatch_cli.fmaps.maps import to_original  # noqa: E402
from fmatch_cli.io.map_files import read_vertex_list  # noqa: E402
from fmatch_cli.matching.network_map import network_p2p  # noqa: E402
from fmatch_cli.nn.checkpoint import load_model  # noqa: E402
from fmatch_cli.nn.diffusion_net import ShapeOps  # noqa: E402
from fmatch_cli.spectral.preprocess import load_shape  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("pairs", nargs="+")
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA"))
    ap.add_argument("--model", default="faust")
    ap.add_argument("--stages", default="30:128,100:256")
    ap.add_argument("--part", default="1/1")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "wks_deform.json"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, _ = load_model(args.model)
    model.eval()
    stages = [[int(m), float(w)] for m, w in (s.split(":") for s in args.stages.split(","))]
    pairs = [p for f in args.pairs for p in val_pairs(args.data, f)]
    i, n = (int(x) for x in args.part.split("/"))
    pairs = pairs[i - 1::n]
    rows = []
    for a, b, ga, gb in pairs:
        ma, sa, _ = load_shape(a)
        mb, sb, _ = load_shape(b)
        oa, ob = ShapeOps.from_shape(sa), ShapeOps.from_shape(sb)
        with torch.no_grad():
            F_a, F_b = model.features(oa), model.features(ob)
            t = time.perf_counter()
            p0 = network_p2p(F_a, F_b, oa, ob, mb.faces, faces_a=ma.faces)[0]
            t0 = time.perf_counter() - t
            t = time.perf_counter()
            X, Y = oa.xyz.double().numpy(), ob.xyz.double().numpy()[p0.numpy()]
            R, tr = kabsch(X, Y, oa.mass.double().numpy())
            placed = dataclasses.replace(oa, xyz=torch.as_tensor(X @ R.T + tr, dtype=oa.xyz.dtype))
            p1 = network_p2p(F_a, F_b, placed, ob, mb.faces, faces_a=ma.faces, coord_weight=1e-6, aligned=True,
                             deform=stages)[0]
            t1 = time.perf_counter() - t
        geo = GeodesicDistances(mb.vertices[mb.to_cleaned], mb.kept[mb.faces])
        gta, gtb = read_vertex_list(ga), read_vertex_list(gb)
        e = [float(geodesic_errors(None, None, to_original(p.cpu().numpy(), ma, mb), gta, gtb, geo=geo).mean() * 100)
             for p in (p0, p1)]
        rows.append(dict(a=os.path.basename(a), b=os.path.basename(b), default=e[0], deform=e[1], s_default=t0,
                         s_deform=t1))
        print(f"{rows[-1]['a']} {rows[-1]['b']}: {e[0]:.3f} -> {e[1]:.3f} ({t0:.1f} s + {t1:.1f} s)", flush=True)
    d, f = np.array([r["default"] for r in rows]), np.array([r["deform"] for r in rows])
    print(f"mean {d.mean():.4f} -> {f.mean():.4f} over {len(rows)} pairs; better {int((f < d).sum())}")
    results = json.load(open(args.out)) if os.path.exists(args.out) else {}
    results[args.stages] = results.get(args.stages, []) + rows
    _write_json(args.out, results)


if __name__ == "__main__":
    main()
