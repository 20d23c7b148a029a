"""Does a change of the code change the maps? Match a fixed set of benchmark pairs through the
command line with two source trees and compare the maps and `--json` entries.

    git worktree add OLD COMMIT             # or any copy of the old src/
    python experiments/same_maps.py --src OLD/src --out BEFORE
    python experiments/same_maps.py --src src --out AFTER --compare BEFORE

Pairs (indices of bench/accuracy.py's dataset_pairs): FAUST_r 0 6 16 24, SMAL_r 0 7 10 100
(7: a doubtful map that adapts), SHREC'16 cuts 0 8 10 15 and holes 0 1 5 11 (8, 1: parts that
adapt), and --method zoomout on FAUST_r 0 and cuts 10. Each pair runs in its own process with
its own spectral cache, one BLAS thread.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "bench"))

from accuracy import dataset_pairs  # noqa: E402

PAIRS = {"faust": [0, 6, 16, 24], "smal": [0, 7, 10, 100], "shrec_cuts": [0, 8, 10, 15], "shrec_holes": [0, 1, 5, 11]}
ZOOMOUT = {"faust": [0], "shrec_cuts": [10]}


def jobs(data):
    for sets, extra, tag in ((PAIRS, [], ""), (ZOOMOUT, ["--method", "zoomout"], "_zoomout")):
        for ds, idx in sets.items():
            pairs = dataset_pairs(data, ds)
            for i in idx:
                yield f"{ds}{tag}_{i}", pairs[i][:2], extra


def summary(path):
    text = open(path).read().split("\n#ERR\n")[0]
    return json.loads(text) if text.strip() else {}


def compare(out, other):
    import numpy as np

    same = True
    for f in sorted(glob.glob(os.path.join(out, "*.npy"))):
        name = os.path.basename(f)[:-4]
        a, b = np.load(os.path.join(other, name + ".npy")), np.load(f)
        ia, ib = summary(os.path.join(other, name + ".json")), summary(os.path.join(out, name + ".json"))
        keys = [k for k in sorted(set(ia) | set(ib))
                if k not in ("seconds", "outputs", "a", "b") and ia.get(k) != ib.get(k)]  # a, b: the input paths
        same &= bool((a == b).all()) and not keys
        print(f"{name:24s} vertices differing {int((a != b).sum()):5d}   --json entries differing: {keys or 'none'}")
    print("the same maps and entries" if same else "DIFFERENT")
    return same


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--src", required=True, help="the src/ folder whose fmatch_cli runs")
    ap.add_argument("--out", required=True, help="folder for the maps (<pair>.npy) and --json (<pair>.json)")
    ap.add_argument("--compare", default=None, help="a folder of an earlier run to compare with")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=os.path.abspath(args.src), OPENBLAS_NUM_THREADS="1",
               FMATCH_CACHE=os.path.join(args.out, "cache"))
    for name, (a, b), extra in jobs(args.data):
        t = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "fmatch_cli", "match", a, b, "-o", os.path.join(args.out, name + ".npy"),
                            "--json", *extra], env=env, capture_output=True, text=True)
        with open(os.path.join(args.out, name + ".json"), "w") as fh:
            fh.write(r.stdout + "\n#ERR\n" + r.stderr)
        print(f"{name} exit {r.returncode}, {time.perf_counter() - t:.1f} s", flush=True)
    if args.compare:
        sys.exit(0 if compare(args.out, args.compare) else 1)


if __name__ == "__main__":
    main()
