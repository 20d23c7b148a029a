"""Does the confidence see a left/right flip? The ground truth of FAUST_r training pairs and the
same ground truth composed with the left/right symmetry (.sym.vts), as dense maps, scored by
fmatch's confidence (fmaps/confidence.py).

    FMATCH_DATA=... python experiments/flip_confidence.py

20 pairs of training shapes (tr_reg_000, 004, ..., 076, each to the one 7 places on). A dense
map sends each vertex of A to the partner of A's nearest ground-truth vertex.
"""
from __future__ import annotations

import os

import numpy as np
from scipy.spatial import cKDTree

from fmatch_cli.fmaps.confidence import map_confidence
from fmatch_cli.spectral.preprocess import load_shape

DATA = os.environ.get("FMATCH_DATA", os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data"))
FAUST = os.path.join(DATA, "FAUST_r")


def vts(name: str, sym: bool = False) -> np.ndarray:
    """0-based ground-truth vertices of a shape (or their left/right mirror partners)."""
    return np.loadtxt(os.path.join(FAUST, "corres", name + (".sym" if sym else "") + ".vts"), dtype=int) - 1


def dense(mesh_a, gt_a: np.ndarray, gt_b: np.ndarray) -> np.ndarray:
    """(n_a,) for each cleaned vertex of A, the partner on B of A's nearest ground-truth vertex."""
    nearest = cKDTree(mesh_a.vertices[mesh_a.to_cleaned[gt_a]]).query(mesh_a.vertices)[1]
    return gt_b[nearest]


def main():
    names = [f"tr_reg_{i:03d}" for i in range(0, 80, 4)]
    rows = []
    for i, a in enumerate(names):
        b = names[(i + 7) % len(names)]
        mesh_a, shape_a, _ = load_shape(os.path.join(FAUST, "off", a + ".off"))
        mesh_b, shape_b, _ = load_shape(os.path.join(FAUST, "off", b + ".off"))
        true = mesh_b.to_cleaned[dense(mesh_a, vts(a), vts(b))]
        flipped = mesh_b.to_cleaned[dense(mesh_a, vts(a), vts(b, sym=True))]
        ct, cf = map_confidence(shape_a, shape_b, true), map_confidence(shape_a, shape_b, flipped)
        rows.append((ct["confidence"], cf["confidence"], ct["residuals"]["orientation"],
                     cf["residuals"]["orientation"]))
    r = np.array(rows)
    print(f"{len(r)} pairs; true maps: confidence {r[:, 0].min():.3f}-{r[:, 0].max():.3f}, orientation "
          f"residual at most {r[:, 2].max():.3f}")
    print(f"flipped maps: confidence {r[:, 1].min():.3f}-{r[:, 1].max():.3f} ({int((r[:, 1] < 0.5).sum())} of "
          f"{len(r)} below 0.5), orientation residual at least {r[:, 3].min():.3f}")


if __name__ == "__main__":
    main()
