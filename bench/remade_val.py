"""A validation folder of FAUST_r training shapes remade in ways `fmatch train --remesh` does not
use exactly, with ground truth, for `fmatch train --val-pairs`.

    python bench/remade_val.py [--data DIR] --out FOLDER [--pairs PAIRS.txt]

FOLDER gets off/ and corres/ holding links to FAUST_r's 80 training shapes (tr_reg_000-079) and
their .vts, and eight remade shapes with their own .vts (for each template point the remade
vertex nearest to the original's):

    dec40   igl.decimate to 40% of the faces (about 2k vertices)   tr_reg_003, tr_reg_017
    dec30   to 30% (about 1.5k)                                     tr_reg_008, tr_reg_064
    noise   Gaussian noise, sd 0.25% of sqrt(area)                  tr_reg_028, tr_reg_044
    aniso   stretched 3x along z, decimated to 45%, stretched back  tr_reg_059, tr_reg_071

(the training pool decimates to 60-80% of the vertices, stretches 2-4x along a random axis and
adds noise of 0.1-0.3%). PAIRS (default FOLDER/val_remade.txt) pairs each remade shape with
the training shape 13 further on (another subject). Train with `--data FOLDER --split S` where
S lists tr_reg_000-079 only, so the remade shapes are never trained on. Seeded: the same
folder every run.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REMADE = ((3, "dec40"), (17, "dec40"), (28, "noise"), (44, "noise"), (59, "aniso"), (71, "aniso"),
          (8, "dec30"), (64, "dec30"))


def remade(v, f, way, rng):
    """(vertices, faces) of the shape (v, f) remade `way` (module docstring)."""
    import igl

    def decimate(v, ratio):
        return igl.decimate(np.asfortranarray(v), np.asfortranarray(f.astype(np.int32)), int(len(f) * ratio))[:2]

    if way.startswith("dec"):
        return decimate(v, int(way[3:]) / 100)
    if way == "noise":
        area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()
        return v + rng.normal(0.0, 0.0025 * np.sqrt(area), v.shape), f
    stretch = np.array([1.0, 1.0, 3.0])
    v2, f2 = decimate(v * stretch, 0.45)
    return v2 / stretch, f2


def main():
    import trimesh
    from scipy.spatial import cKDTree

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--out", required=True, help="the folder to write (off/, corres/)")
    ap.add_argument("--pairs", default=None, help="the pairs file [default: OUT/val_remade.txt]")
    args = ap.parse_args()
    root = os.path.join(args.data, "FAUST_r")
    if not os.path.isdir(root):
        sys.exit(f"FAUST_r not found under {args.data}: set FMATCH_DATA or --data")
    for sub in ("off", "corres"):
        os.makedirs(os.path.join(args.out, sub), exist_ok=True)
    for i in range(80):
        for sub, ext in (("off", ".off"), ("corres", ".vts")):
            dst = os.path.join(args.out, sub, f"tr_reg_{i:03d}{ext}")
            if not os.path.lexists(dst):
                os.symlink(os.path.abspath(os.path.join(root, sub, f"tr_reg_{i:03d}{ext}")), dst)
    rng, pairs = np.random.default_rng(7), []
    for i, way in REMADE:
        mesh = trimesh.load(os.path.join(root, "off", f"tr_reg_{i:03d}.off"), process=False)
        v, f = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces)
        v2, f2 = remade(v, f, way, rng)
        name = f"tr_reg_{i:03d}_{way}"
        trimesh.Trimesh(v2, f2, process=False).export(os.path.join(args.out, "off", name + ".off"))
        vts = np.loadtxt(os.path.join(root, "corres", f"tr_reg_{i:03d}.vts"), dtype=np.int64) - 1
        np.savetxt(os.path.join(args.out, "corres", name + ".vts"), cKDTree(v2).query(v[vts])[1] + 1, fmt="%d")
        pairs.append(f"{name} tr_reg_{(i + 13) % 80:03d}")
        print(f"{name}: {len(v2)} vertices")
    out = args.pairs or os.path.join(args.out, "val_remade.txt")
    with open(out, "w") as fh:
        fh.write("\n".join(pairs) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
