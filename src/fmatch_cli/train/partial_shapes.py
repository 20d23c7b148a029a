"""Partial shapes made from a full mesh: plane cuts and geodesic holes, as in SHREC'16 partial.

Both generators take the vertices (n, 3) and faces (f, 3) of a full triangle mesh and a numpy
Generator, and return (kept (m,), faces (g, 3)): the indices of the full mesh's vertices that
the partial shape keeps and its faces re-indexed into them, so that ``verts[kept], faces`` is
the partial mesh and ``kept`` is its map to the full shape (for each partial vertex its full
vertex). The result is one connected piece with an open boundary and no unreferenced vertex,
holding a share of the full mesh's triangle area within `keep`; draws that miss it (a piece
that falls apart, too little area left) are redrawn, so the same Generator state gives the
same shape.
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError

MAX_TRIES = 200
CUT_KEEP, HOLES_KEEP = (0.5, 0.8), (0.6, 0.9)  # default shares of the area a part keeps
HOLES_COUNT = (1, 3)  # default number of holes of a holed part (inclusive)


def plane_cut(verts, faces, rng, keep=CUT_KEEP):
    """(kept vertex indices (m,), faces (g, 3) into them): the largest piece on one side of a
    random plane through the shape (a random direction, its height at a random quantile of the
    vertices' heights), holding a fraction of the area within `keep`."""
    verts, faces = _arrays(verts, faces)
    total = _area(verts, faces)
    for _ in range(MAX_TRIES):
        normal = rng.normal(size=3)
        height = verts @ (normal / np.linalg.norm(normal))
        side = height < np.quantile(height, rng.uniform(*keep))
        out = _accept(verts, faces, side, total, keep)
        if out is not None:
            return out
    raise _failed("plane cut", keep)


def geodesic_holes(verts, faces, rng, n_holes=HOLES_COUNT, keep=HOLES_KEEP):
    """(kept vertex indices (m,), faces (g, 3) into them): the shape less the vertices within
    one radius of n_holes[0]-n_holes[1] random centres (inclusive), distances along the edge graph;
    the radius removes a random share of the area drawn from 1 - `keep`, and the largest
    piece left is kept when its area fraction lies within `keep`."""
    from scipy.sparse.csgraph import dijkstra

    from ..geometry.graphs import edge_graph
    from ..matching.coverage import vertex_areas

    verts, faces = _arrays(verts, faces)
    total = _area(verts, faces)
    graph = edge_graph(verts, faces)
    areas = vertex_areas(verts, faces)
    for _ in range(MAX_TRIES):
        count = int(rng.integers(n_holes[0], n_holes[1] + 1))
        centres = rng.choice(len(verts), size=count, replace=False)
        dist = dijkstra(graph, indices=centres, min_only=True)          # (n,) to the nearest centre
        order = np.argsort(dist, kind="stable")
        removed = (1.0 - rng.uniform(*keep)) * areas.sum()
        cut = int(np.searchsorted(np.cumsum(areas[order]), removed))
        inside = np.zeros(len(verts), bool)
        inside[order[:cut]] = True
        out = _accept(verts, faces, ~inside, total, keep)
        if out is not None:
            return out
    raise _failed("geodesic holes", keep)


def partial_shape(verts, faces, rng, variant: int, min_area: float | None = None, n_holes=HOLES_COUNT):
    """(kept, faces, kind) of one partial shape: a plane cut for an even `variant`, geodesic
    holes for an odd one (half of each, as SHREC'16 partial has cuts and holes). min_area: the
    smallest share of the area a part keeps, for both kinds [default: CUT_KEEP, HOLES_KEEP];
    n_holes: (fewest, most) holes of a holed part."""
    cut_keep, holes_keep = CUT_KEEP, HOLES_KEEP
    if min_area is not None:
        if not 0 < min_area < cut_keep[1]:
            raise InputError(f"the smallest share of area a part keeps must lie in (0, {cut_keep[1]}), not {min_area}")
        cut_keep, holes_keep = (min_area, cut_keep[1]), (min_area, holes_keep[1])
    if variant % 2 == 0:
        return (*plane_cut(verts, faces, rng, keep=cut_keep), "cut")
    return (*geodesic_holes(verts, faces, rng, n_holes=n_holes, keep=holes_keep), "holes")


def _arrays(verts, faces):
    from ..io.mesh import triangle_arrays

    return triangle_arrays(verts, faces, "partial shapes are cut from triangle meshes, not point clouds")


def _area(verts, faces) -> float:
    from ..io.mesh import face_areas

    return float(face_areas(verts, faces).sum())


def _accept(verts, faces, inside, total, keep):
    """(kept, faces) of the largest connected piece of the faces with every vertex `inside`
    (n,) bool, by area, when it is open and its share of `total` area lies within `keep`;
    else None."""
    from ..io.mesh import components, face_areas, unique_edges

    n = len(verts)
    f = faces[inside[faces].all(axis=1)]
    if len(f) == 0:
        return None
    _, label = components(n, np.concatenate([f[:, [0, 1]], f[:, [1, 2]]]))
    face_label = label[f[:, 0]]
    piece_area = np.bincount(face_label, weights=face_areas(verts, f))
    f = f[face_label == np.argmax(piece_area)]
    if not keep[0] <= piece_area.max() / total <= keep[1]:
        return None
    kept = np.unique(f.ravel())
    new = np.full(n, -1, np.int64)
    new[kept] = np.arange(len(kept))
    f = new[f]
    if not (unique_edges(f, len(kept))[1] == 1).any():  # no boundary: a closed piece
        return None
    return kept, f


def _failed(kind, keep):
    return InputError(f"no {kind} of this mesh keeps one connected piece with {keep[0]:.0%}-{keep[1]:.0%} "
                      f"of its area in {MAX_TRIES} tries")
