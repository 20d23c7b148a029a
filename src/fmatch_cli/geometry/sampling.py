"""Point samples of shapes."""
from __future__ import annotations

import numpy as np


def farthest_points(points: np.ndarray, m: int, seed: int = 0) -> np.ndarray:
    """(m,) indices of a farthest-point sample of points (n, d) (Euclidean), from a seeded start."""
    n = points.shape[0]
    if m >= n:
        return np.arange(n)
    idx = np.empty(m, dtype=np.int64)
    idx[0] = np.random.default_rng(seed).integers(n)
    d = ((points - points[idx[0]]) ** 2).sum(1)
    for i in range(1, m):
        idx[i] = int(d.argmax())
        d = np.minimum(d, ((points - points[idx[i]]) ** 2).sum(1))
    return idx
