"""Which way a surface's faces are wound: outward (normals away from the enclosed side) or inward.

The network's gradient features and the confidence's orientation residual read the faces'
winding: a shape wound inward looks to them like its mirror image, so its map would come out
left/right flipped and still look consistent. Whole shapes are therefore wound outward before
the spectral stage (spectral/preprocess.py). An open surface with a long boundary (a part, a
sheet) has no inside to tell: a folded plate encloses as much "volume" about its centroid as a
body, either way round, so it is left as it is.
"""
from __future__ import annotations

import numpy as np

from ..settings import DEFAULTS


def enclosed_volume(verts, faces) -> float:
    """The signed volume the faces enclose about their area-weighted centroid, over area^1.5:
    positive where they are wound outward (a closed shape: its volume; a part: the cone of its
    surface from its centroid), about 0 for a flat patch, and the same with its sign turned for
    the faces in the other order. Scale-free: 0.094 for a sphere, 0.01-0.05 for bodies and parts."""
    v = np.asarray(verts, dtype=np.float64)
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    n = np.cross(b - a, c - a)                               # 2 x area x unit normal
    area = 0.5 * np.linalg.norm(n, axis=1)
    total = float(area.sum())
    if total <= 0:
        return 0.0
    centre = (a + b + c) / 3.0
    origin = (centre * area[:, None]).sum(0) / total
    return float(((centre - origin) * n).sum() / 6.0 / total ** 1.5)


def outward(mesh, inward: float = DEFAULTS.partial.inward_volume,
            min_boundary: float = DEFAULTS.partial.min_boundary):
    """The mesh with its faces wound outward: reversed where it is whole (closed, or its longest
    boundary loop under min_boundary: a scan's small holes, io.mesh.Mesh.longest_boundary) and
    enclosed_volume is below -inward, with a warning. A point cloud, an open part, or a mesh
    already outward is returned as it is."""
    import dataclasses

    if mesh.is_point_cloud or mesh.longest_boundary >= min_boundary or \
            enclosed_volume(mesh.vertices, mesh.faces) >= -inward:
        return mesh
    return dataclasses.replace(mesh, faces=np.ascontiguousarray(mesh.faces[:, ::-1]),
                               warnings=mesh.warnings + ["its faces are wound inward (normals into the shape): "
                                                         "matched with their order reversed"])
