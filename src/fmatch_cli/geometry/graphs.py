"""Edge graphs of meshes and point clouds, for graph (Dijkstra) distances."""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.spatial import cKDTree

from ..io.mesh import unique_edges
from ..settings import DEFAULTS


def edge_graph(X, faces, neighbours: int = DEFAULTS.partial.graph_neighbours) -> csr_matrix:
    """(n, n) symmetric sparse graph of the mesh edges of the points X (n, 3), weighted by their
    Euclidean length; for a point cloud (no faces) each point joined to its `neighbours`
    nearest. Zero lengths (coincident points) are kept as 1e-12 of the shape's extent, so that
    they still read as edges."""
    X = np.asarray(X, dtype=np.float64)
    n = len(X)
    if len(faces):
        e = unique_edges(np.asarray(faces, dtype=np.int64), n)[0]
    else:
        _, idx = cKDTree(X).query(X, k=min(neighbours + 1, n))
        pairs = np.stack([np.repeat(np.arange(n), idx.shape[1] - 1), idx[:, 1:].ravel()], 1)
        e = np.unique(np.sort(pairs, axis=1), axis=0)
    e = e[e[:, 0] != e[:, 1]]
    w = np.linalg.norm(X[e[:, 0]] - X[e[:, 1]], axis=1)
    w = np.maximum(w, 1e-12 * max(float(np.ptp(X, axis=0).max()), 1e-300))
    i, j = np.concatenate([e[:, 0], e[:, 1]]), np.concatenate([e[:, 1], e[:, 0]])
    return coo_matrix((np.concatenate([w, w]), (i, j)), shape=(n, n)).tocsr()
