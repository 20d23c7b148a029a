"""Which part of B a partial A covers: the support of the map p2p_ab, grown into a region.

The vertices of B that p2p_ab hits sample the region A stands for, but they leave gaps where
A is coarser than B and where the map piles many vertices of A onto few of B (on cut FAUST_r
training shapes the partial path's map hits about a quarter as many vertices as A has, with
90-99% of them inside the true region). So the region is found in two steps over B's surface
(distances along its edge graph, so that nearby but separate parts, a hand beside a hip, are
not bridged; Euclidean for a point cloud):
1. the core: the morphological closing of the hit set (every vertex within r of a hit, less
   those within r of a vertex left out), r = `factor` times the median distance from a hit
   to its nearest other hit and at least B's median edge length, less connected pieces
   holding under `min_piece` of its area (stray matches);
2. where A's share of B's area is known (A and B at the same scale, as the partial-shape
   rule assumes), the core grows by distance from it until it holds that share of B's area.
bench/coverage.py measures both steps (docs/partial.md).
"""
from __future__ import annotations

import numpy as np

from ..settings import DEFAULTS


def vertex_areas(verts, faces) -> np.ndarray:
    """(n,) a third of the area of the faces around each vertex (1 each for a point cloud)."""
    from ..io.mesh import face_areas

    v, f = np.asarray(verts, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return np.ones(len(v))
    return np.bincount(f.ravel(), weights=np.repeat(face_areas(v, f) / 3.0, 3), minlength=len(v))


def _radius(verts_b, faces_b, hits) -> float:
    from scipy.spatial import cKDTree

    pts = verts_b[hits]
    r = 0.0
    if len(pts) > 1:
        d, _ = cKDTree(pts).query(pts, k=2)
        r = float(np.median(d[:, 1]))
    if len(faces_b):
        e = np.concatenate([faces_b[:, [0, 1]], faces_b[:, [1, 2]], faces_b[:, [2, 0]]])
        r = max(r, float(np.median(np.linalg.norm(verts_b[e[:, 0]] - verts_b[e[:, 1]], axis=1))))
    return r


def _drop_small_pieces(mask, faces_b, areas, min_piece):
    from ..io.mesh import components

    inside = faces_b[mask[faces_b].all(axis=1)]
    _, label = components(len(mask), np.concatenate([inside[:, [0, 1]], inside[:, [1, 2]]]))
    piece_area = np.bincount(label[mask], weights=areas[mask], minlength=label.max() + 1)
    keep = piece_area >= min_piece * areas[mask].sum()
    return mask & keep[label]


def _within(verts_b, graph_b, sources, targets, r) -> np.ndarray:
    """(len(targets),) bool: whether each target vertex lies within r of a source vertex."""
    if graph_b is None:
        from scipy.spatial import cKDTree

        d, _ = cKDTree(verts_b[sources]).query(verts_b[targets], distance_upper_bound=r)
        return np.isfinite(d)
    from scipy.sparse.csgraph import dijkstra

    d = dijkstra(graph_b, indices=sources, min_only=True, limit=r)
    return np.isfinite(d[targets])


def coverage_mask(p2p_ab, verts_b, faces_b, area_fraction: float | None = None, factor: float = DEFAULTS.coverage.factor,
                  min_piece: float = DEFAULTS.coverage.min_piece) -> np.ndarray:
    """(n_b,) bool: the vertices of B that A covers under p2p_ab (for each vertex of A a
    vertex of B): the core around the vertices hit, grown to `area_fraction` of B's area
    where given (module docstring)."""
    from ..geometry.graphs import edge_graph

    verts_b = np.asarray(verts_b, dtype=np.float64)
    faces_b = np.asarray(faces_b, dtype=np.int64).reshape(-1, 3)
    hits = np.unique(np.asarray(p2p_ab, dtype=np.int64))
    n_b = len(verts_b)
    graph_b = edge_graph(verts_b, faces_b) if len(faces_b) else None
    areas = vertex_areas(verts_b, faces_b)
    r = factor * _radius(verts_b, faces_b, hits)
    dilated = _within(verts_b, graph_b, hits, np.arange(n_b), r)
    mask = dilated.copy()
    if not dilated.all():
        inside = np.flatnonzero(dilated)
        mask[inside[_within(verts_b, graph_b, np.flatnonzero(~dilated), inside, r)]] = False
        mask[hits] = True
    if len(faces_b) and min_piece > 0:
        mask = _drop_small_pieces(mask, faces_b, areas, min_piece)
    if area_fraction is not None and 0 < area_fraction < 1 and mask.any():
        mask = _grow(mask, verts_b, graph_b, areas, area_fraction)
    return mask


def _grow(core, verts_b, graph_b, areas, area_fraction):
    """The core and the vertices nearest to it, in order of distance, up to area_fraction of
    B's area (the core is kept whole)."""
    if graph_b is None:
        from scipy.spatial import cKDTree

        dist, _ = cKDTree(verts_b[core]).query(verts_b)
    else:
        from scipy.sparse.csgraph import dijkstra

        dist = dijkstra(graph_b, indices=np.flatnonzero(core), min_only=True)
    order = np.argsort(dist, kind="stable")
    count = int(np.searchsorted(np.cumsum(areas[order]), area_fraction * areas.sum())) + 1
    mask = core.copy()
    mask[order[:count]] = True
    return mask


def coverage_summary(mask, verts_b, faces_b) -> dict:
    """{'vertices': covered vertex count, 'area_fraction': covered share of B's vertex area}."""
    areas = vertex_areas(verts_b, faces_b)
    return dict(vertices=int(mask.sum()), area_fraction=round(float(areas[mask].sum() / areas.sum()), 4))


def region_iou(mask_pred, mask_true, areas) -> float:
    """Area-weighted intersection over union of two vertex masks."""
    union = areas[mask_pred | mask_true].sum()
    return float(areas[mask_pred & mask_true].sum() / union) if union > 0 else 1.0
