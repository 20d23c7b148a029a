"""A part in another pose: a rigid piece of it placed on B, and the rest by geodesic distances.

A scan of a person in another pose than the template does not lie on it as one rigid body, but
its largest near-rigid piece (a torso) does. Registered rigidly with the fit trimmed to half of
A (rigid.register_part, keep 0.5), that piece gives exact pairs; from anchors spread over it,
every vertex of A is matched to the vertex of B with the nearest geodesic distances to the
anchors' images. Geodesic distances survive a change of pose (a near-isometry), and anchors
placed on both sides of the body tell left from right, which a part's learned features may not.
Anchors on one piece tell distances far from it poorly, so a kept map is matched once more
(`spread_map`) from anchors spread over the points of A whose images it keeps consistent.

The map is only as good as the isometry: between different shapes it can be worse than the
network's, and a piece placed mirrored gives a mirrored map. So matching/partial.py keeps it only where
two residuals say so: its geodesic distortion (`geodesic_distortion`) against the network
map's, and the share of A's area it turns over (confidence.orientation).

Direction: p2p_ab (n_a,) gives for each vertex of A a vertex of B. Points (n, 3) float64 rows
in one frame and unit (B's unit-area frame in matching/partial.py); faces (m, 3), empty for a point cloud.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from ..geometry.rigid import RigidFit
from ..geometry.sampling import farthest_points
from ..settings import DEFAULTS, PartialSettings

_S = DEFAULTS.partial  # every tuned value: settings.PartialSettings


def placed_piece(fit: RigidFit, G_a: csr_matrix, distance: float = _S.piece_distance) -> np.ndarray:
    """Indices of A's points in the largest connected piece (along G_a) that fit places within
    `distance` of B's vertices (B's vertex spacings)."""
    near = np.flatnonzero(fit.distances < distance)
    if len(near) == 0:
        return near
    _, label = connected_components(G_a[near][:, near], directed=False)
    return near[label == np.bincount(label).argmax()]


def _distances(G: csr_matrix, sources: np.ndarray) -> np.ndarray:
    """(n, s) graph distances from the sources, unreachable points at 10 times the largest."""
    D = dijkstra(G, indices=sources).T
    finite = np.isfinite(D)
    D[~finite] = 10 * (D[finite].max() if finite.any() else 1.0)
    return D


def by_distances(G_a: csr_matrix, G_b: csr_matrix, anc_a: np.ndarray, anc_b: np.ndarray) -> np.ndarray:
    """(n_a,) for each point of A, the vertex of B whose graph distances (G_b) to the anchors
    anc_b (s,) are nearest its own (G_a) to the anchors anc_a (s,) they correspond to."""
    return cKDTree(_distances(G_b, anc_b)).query(_distances(G_a, anc_a))[1]


def sample_count(n_a: int, n_b: int, cfg: PartialSettings = _S) -> int:
    """How many points consistent_points tests on shapes of n_a and n_b points:
    cfg.consistency_samples, fewer where that many Dijkstra runs on each graph would pass
    cfg.consistency_budget distances (each run costs time and memory in proportion to the
    shape's size), and 0 where that leaves fewer than cfg.consistency_min (by default: over
    120k points in all)."""
    count = int(min(cfg.consistency_samples, cfg.consistency_budget // max(n_a + n_b, 1)))
    return count if count >= cfg.consistency_min else 0


def consistent_points(X_a: np.ndarray, G_a: csr_matrix, G_b: csr_matrix, p2p_ab: np.ndarray,
                      samples: int | None = None, tolerance: float = _S.consistency_tolerance) -> np.ndarray:
    """Indices of A's points whose images under p2p_ab keep their graph distances to each other:
    of `samples` [default: sample_count] farthest points of X_a, the largest group found with every pairwise
    |d_A - d_B| under 2 * tolerance times A's mean distance (points taken greedily by the
    leading eigenvector of the agreement matrix exp(-(|d_A - d_B| / (tolerance * mean))^2),
    the pair-consistency of spectral matching)."""
    S = farthest_points(X_a, sample_count(G_a.shape[0], G_b.shape[0]) if samples is None else samples)
    D_a = _distances(G_a, S)[S]                            # (s, s)
    E = np.abs(D_a - _distances(G_b, p2p_ab[S])[p2p_ab[S]]) / (max(float(D_a.mean()), 1e-300) * tolerance)
    M = np.exp(-E ** 2)
    np.fill_diagonal(M, 0.0)
    lead = np.abs(np.linalg.eigh(M)[1][:, -1])
    chosen: list[int] = []
    for i in np.argsort(-lead, kind="stable"):
        if all(E[i, j] < 2.0 for j in chosen):
            chosen.append(int(i))
    return S[np.array(chosen, dtype=np.int64)]


def anchored_map(X_a: np.ndarray, fit: RigidFit, G_a: csr_matrix, G_b: csr_matrix,
                 cfg: PartialSettings = _S) -> tuple[np.ndarray, dict]:
    """(p2p_ab (n_a,), info): with fit placing A's points X_a (n_a, 3) on B, and G_a, G_b their
    edge graphs, the points of A's placed piece (placed_piece) go to their nearest vertices of B
    (fit.nearest), every other point to the vertex of B whose graph distances to the anchors'
    images are nearest its own to the anchors (by_distances; cfg.anchors farthest points of the
    piece, preferring its points within cfg.anchor_distance); info: piece (its share of A's points),
    anchors. A piece of under 3 points: fit.nearest."""
    piece, anchors = placed_piece(fit, G_a, cfg.piece_distance), cfg.anchors
    if len(piece) < 3:
        return fit.nearest.copy(), dict(piece=round(len(piece) / len(X_a), 4), anchors=0)
    tight = piece[fit.distances[piece] < cfg.anchor_distance]
    among = tight if len(tight) >= anchors else piece
    anc_a = among[farthest_points(X_a[among], anchors)]
    p2p_ab = by_distances(G_a, G_b, anc_a, fit.nearest[anc_a])
    p2p_ab[piece] = fit.nearest[piece]
    return p2p_ab, dict(piece=round(len(piece) / len(X_a), 4), anchors=int(len(anc_a)))


def spread_map(X_a: np.ndarray, p2p_ab: np.ndarray, G_a: csr_matrix, G_b: csr_matrix,
               keep: np.ndarray | None = None, spread: int = _S.anchored_spread,
               cfg: PartialSettings = _S) -> tuple[np.ndarray, int]:
    """(p2p_ab (n_a,), anchors): the map by distances (by_distances) again, from `spread`
    anchors spread over the points of all of A that p2p_ab keeps consistent
    (consistent_points), anchored_map's anchors being on one piece, which tells distances far
    from it poorly; the points `keep` (indices of A, the placed piece) keep their images. Where
    fewer than 3 points agree, or the shapes are too large to test any (sample_count 0),
    p2p_ab unchanged and 0."""
    samples = sample_count(G_a.shape[0], G_b.shape[0], cfg) if spread > 0 else 0
    agree = consistent_points(X_a, G_a, G_b, p2p_ab, samples, cfg.consistency_tolerance) if samples else []
    if len(agree) < 3:
        return p2p_ab, 0
    anc_a = agree[farthest_points(X_a[agree], spread)]
    out = by_distances(G_a, G_b, anc_a, p2p_ab[anc_a])
    if keep is not None:
        out[keep] = p2p_ab[keep]
    return out, int(len(anc_a))


def distortion_of(X_a: np.ndarray, G_a: csr_matrix, G_b: csr_matrix, sources: int = _S.distortion_sources):
    """p2p_ab -> its geodesic_distortion (float), read from `sources` farthest points of A (X_a),
    whose graph distances on A (G_a) are computed once here for every map measured."""
    src = farthest_points(X_a, sources, seed=1)
    D_a = dijkstra(G_a, indices=src)
    return lambda p2p_ab: geodesic_distortion(D_a, G_b, np.asarray(p2p_ab), src)


def geodesic_distortion(D_a: np.ndarray, G_b: csr_matrix, p2p_ab: np.ndarray, sources: np.ndarray) -> float:
    """The mean |d_A(s, x) - d_B(p2p_ab[s], p2p_ab[x])| over the sources s (indices of A) and
    every point x of A they reach, relative to the mean d_A(s, x): 0 for an isometry matched
    exactly (graph distances, so a little above 0 for two meshings of one surface). D_a (s, n_a):
    the graph distances on A from the sources, dijkstra(G_a, indices=sources), shared by every
    map compared."""
    D_b = dijkstra(G_b, indices=p2p_ab[sources])[:, p2p_ab]
    ok = np.isfinite(D_a) & (D_a > 0) & np.isfinite(D_b)
    return float(np.abs(D_a[ok] - D_b[ok]).mean() / max(D_a[ok].mean(), 1e-300)) if ok.any() else float("inf")

