"""The pyFM pipeline (pyfmaps, not a dependency of fmatch) on a pairs file, scored by fmatch's
evaluation: a measured peer for the training-free path (docs/axiomatic.md).

pyFM's quick-start settings: WKS (every 2nd descriptor), a 30 x 30 map with w_descr 1, w_lap
0.1, w_dcomm 1, w_orient 1, then ZoomOut (16 steps of 5). Install it beside fmatch to run:

    pip install pyfmaps
    python bench/pyfm_peer.py bench/val_pairs/faust_zoomout.txt

Prints each pair's mean geodesic error x100 and the mean; skips when pyFM is not installed.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "src"))
sys.path.insert(0, HERE)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("pairs", help="a pairs file of shape names (bench/val_pairs/*.txt)")
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    args = ap.parse_args()
    try:
        from pyFM.functional import FunctionalMapping
        from pyFM.mesh import TriMesh
    except ImportError:
        sys.exit("pyFM is not installed (pip install pyfmaps); nothing measured")
    if not os.path.isdir(args.data):
        sys.exit(f"benchmark data not found at {args.data}: set FMATCH_DATA or --data")
    from accuracy import val_pairs

    from fmatch_cli.evaluate import GeodesicDistances, geodesic_errors
    from fmatch_cli.io.map_files import read_vertex_list

    errs = []
    for a, b, ga, gb in val_pairs(args.data, args.pairs):
        t = time.perf_counter()
        mesh_b = TriMesh.load(b, area_normalize=True, center=True)  # pyFM's mesh1: its p2p_21 maps A -> B
        mesh_a = TriMesh.load(a, area_normalize=True, center=True)
        model = FunctionalMapping(mesh_b, mesh_a)
        model.preprocess(descr_type="WKS", subsample_step=2)
        model.fit(K=30, w_descr=1e0, w_lap=1e-1, w_dcomm=1e0, w_orient=1e0)
        p2p_ab = model.get_p2p(model.zoomout_refine(nit=16, step=5))
        geo = GeodesicDistances(np.asarray(mesh_b.vertices), np.asarray(mesh_b.faces))
        errs.append(float(geodesic_errors(None, None, p2p_ab, read_vertex_list(ga), read_vertex_list(gb), geo=geo).mean() * 100))
        print(f"{os.path.basename(a)} {os.path.basename(b)} {errs[-1]:.2f} ({time.perf_counter() - t:.1f} s)", flush=True)
    print(f"mean {np.mean(errs):.2f} over {len(errs)} pairs")


if __name__ == "__main__":
    main()
