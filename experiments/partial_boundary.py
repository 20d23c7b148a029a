"""How long is the boundary of a part, and of a whole shape with a scan's small holes?

    FMATCH_DATA=... python experiments/partial_boundary.py

For 20 FAUST_r and 16 SMAL_r training shapes: their cut and holed parts (train/partial_shapes.py,
as bench/partial_val.py makes them; 4 variants x smallest kept share 0.2 and 0.5, those under
90% of the area) and the same shapes with the 1-rings of 1, 3 and 6 random vertices removed.
Prints the range of Mesh.longest_boundary (the longest boundary loop / sqrt(area)) of each
group, from which partial.min_boundary was chosen (docs/defaults.md).
"""
from __future__ import annotations

import os

import numpy as np

from fmatch_cli.io.mesh import face_areas, load_mesh, validate
from fmatch_cli.train.partial_shapes import partial_shape

DATA = os.environ.get("FMATCH_DATA", os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data"))


def compact(v, f):
    used = np.unique(f)
    remap = -np.ones(len(v), int)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


def small_holes(v, f, rng, n):
    """The shape with the 1-rings of n random vertices removed (a scan's small holes)."""
    drop = np.zeros(len(f), bool)
    for s in rng.choice(len(v), n, replace=False):
        drop |= (f == s).any(1)
    return compact(v, f[~drop])


def main():
    faust = [("FAUST_r", f"tr_reg_{i:03d}") for i in range(0, 80, 4)]
    with open(os.path.join(DATA, "SMAL_r", "train.txt")) as fh:
        smal = [("SMAL_r", ln.strip()) for ln in fh if ln.strip()][::2]
    rng = np.random.default_rng(0)
    parts, holed = {"cut": [], "holes": []}, {1: [], 3: [], 6: []}
    for ds, name in faust + smal:
        m = load_mesh(os.path.join(DATA, ds, "off", name + ".off"))
        area = face_areas(m.vertices, m.faces).sum()
        for variant in range(4):
            for min_area in (0.2, 0.5):
                kept, f, kind = partial_shape(m.vertices, m.faces, rng, variant, min_area)
                part = validate(name, m.vertices[kept], f)
                if face_areas(part.vertices, part.faces).sum() / area < 0.9:
                    parts[kind].append(part.longest_boundary)
        for n in holed:
            holed[n].append(validate(name, *small_holes(m.vertices, m.faces, rng, n)).longest_boundary)
    for kind, vals in parts.items():
        print(f"parts, {kind}: {len(vals)}, longest boundary {min(vals):.3f} to {max(vals):.3f}")
    for n, vals in holed.items():
        print(f"whole, {n} small holes: {len(vals)}, longest boundary {min(vals):.3f} to {max(vals):.3f}")


if __name__ == "__main__":
    main()
