"""Rigid registration of a part onto a full shape (trimmed ICP from several starts).

A scan of an object, or a cut of a shape in the pose of its full model, lies on the full
shape once moved rigidly into place; the network's map, vague on small parts, may still send
it to the wrong end. Point-to-plane ICP (each point of A to the tangent plane at its
nearest vertex of B, a proper rotation and a translation fitted to the nearest pairs) from a
few starts finds that motion; its residual (the median distance from A's moved points to B's
vertices, in B's vertex spacings) says whether A lies on B: near 0 for a part cut from B, about
a spacing or more where the pose differs. Plain numpy / scipy; points as (n, 3) float64 rows, moved as X @ R.T + t.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..settings import DEFAULTS
from .sampling import farthest_points


@dataclass
class RigidFit:
    R: np.ndarray        # (3, 3) proper rotation
    t: np.ndarray        # (3,)
    residual: float      # a quantile (by default the median) of `distances`
    start: str           # which start it came from
    nearest: np.ndarray  # (n_a,) the vertex of B nearest each moved point of A
    distances: np.ndarray  # (n_a,) the distance to it, in B's vertex spacings

    def apply(self, X: np.ndarray) -> np.ndarray:
        """(n, 3) the points X (n, 3) moved: X @ R.T + t."""
        return X @ self.R.T + self.t


def kabsch(X: np.ndarray, Y: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(R (3, 3), t (3,)): the proper rotation and translation minimising
    sum_i w_i |R x_i + t - y_i|^2 over the rows of X, Y (n, 3), weights w (n,) [default: 1]."""
    w = np.ones(len(X)) if w is None else np.asarray(w, dtype=np.float64)
    w = w / max(w.sum(), 1e-300)
    cx, cy = w @ X, w @ Y
    H = (X - cx).T @ (w[:, None] * (Y - cy))
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, cy - R @ cx


def normals_of(X: np.ndarray, tree: cKDTree | None = None, k: int = 10) -> np.ndarray:
    """(n, 3) unit normals of the points X (n, 3) by local PCA over their k nearest points (the
    least-variance axis; sign arbitrary, which point-to-plane distances ignore), for meshes and
    point clouds alike."""
    tree = cKDTree(X) if tree is None else tree
    _, idx = tree.query(X, k=min(k, len(X)))
    nb = X[idx] - X[idx].mean(1, keepdims=True)                # (n, k, 3)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))  # ascending
    return vecs[:, :, 0]


def _rotvecs(w: np.ndarray) -> np.ndarray:
    """(S, 3, 3) the rotations by the vectors w (S, 3) (axis times angle, Rodrigues)."""
    a = np.linalg.norm(w, axis=1)
    k = w / np.maximum(a, 1e-300)[:, None]
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K = K - K.transpose(0, 2, 1)
    s, c = np.sin(a)[:, None, None], (1 - np.cos(a))[:, None, None]
    return np.eye(3) + s * K + c * K @ K


def icp(X_a: np.ndarray, tree_b: cKDTree, R: np.ndarray, t: np.ndarray, normals_b: np.ndarray | None = None,
        iters: int = 50, keep: float = 0.9, tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R, t, distances): trimmed point-to-plane ICP of the points X_a (n_a, 3) onto the vertices
    of B in tree_b (normals normals_b (n_b, 3), normals_of by default), from the motion (R (3, 3),
    t (3,)), or from S motions at once (R (S, 3, 3), t (S, 3); then R, t and distances (S, n_a)
    come back batched). Each iteration pairs every moved point with its nearest vertex of B,
    keeps the share `keep` nearest, and takes the small motion that best brings them onto the
    tangent planes there (point-to-point stalls half a vertex spacing away); it stops when every
    motion's step is below tol (radians, and lengths relative to A's size). distances: from the
    final moved points to their nearest vertices of B."""
    one = np.ndim(R) == 2
    R, t = (np.asarray(R, float)[None], np.asarray(t, float)[None]) if one else (np.asarray(R, float),
                                                                                 np.asarray(t, float))
    Y = tree_b.data
    N = normals_of(Y, tree_b) if normals_b is None else normals_b
    S, n = len(R), len(X_a)
    size = float(np.linalg.norm(X_a - X_a.mean(0), axis=1).mean()) or 1.0
    m = max(3, int(keep * n))
    for _ in range(iters):
        P = np.einsum("sij,nj->sni", R, X_a) + t[:, None]              # (S, n, 3)
        dist, idx = tree_b.query(P.reshape(-1, 3))
        dist, idx = dist.reshape(S, n), idx.reshape(S, n)
        w = (dist <= np.partition(dist, m - 1, axis=1)[:, m - 1:m]).astype(float)  # (S, n) the kept pairs
        q, nq = Y[idx], N[idx]
        J = np.concatenate([np.cross(P, nq), nq], axis=2)               # (S, n, 6): d/d(omega, tau) of (p - q) . n
        r = ((q - P) * nq).sum(2)
        JtJ = np.einsum("sn,sni,snj->sij", w, J, J)
        scale = np.trace(JtJ, axis1=1, axis2=2)[:, None, None] / 6 + 1e-300  # damped: singular on a plane or a tube
        step = np.linalg.solve(JtJ + 1e-9 * scale * np.eye(6), np.einsum("sn,sni,sn->si", w, J, r)[..., None])[..., 0]
        dR = _rotvecs(step[:, :3])
        R, t = dR @ R, np.einsum("sij,sj->si", dR, t) + step[:, 3:]
        if np.linalg.norm(step[:, :3], axis=1).max() < tol and np.linalg.norm(step[:, 3:], axis=1).max() < tol * size:
            break
    dist, _ = tree_b.query((np.einsum("sij,nj->sni", R, X_a) + t[:, None]).reshape(-1, 3))
    dist = dist.reshape(S, n)
    return (R[0], t[0], dist[0]) if one else (R, t, dist)




def register_part(X_a: np.ndarray, X_b: np.ndarray, starts: dict, more: tuple = (),
                  enough: float | None = None, rounds=None, keep: float = 0.9, share: float = 0.5) -> RigidFit:
    """The best rigid fit of the points X_a (n_a, 3) onto the vertices X_b (n_b, 3), from the
    starts {name: (R, t)}: in each round (points, iterations, kept)
    ICP (trimmed to the share `keep` nearest pairs) runs from every remaining start on that many
    of A's points (a fixed sample), and the `kept` fits with the least residual go on; the
    residual is the `share` quantile of the nearest-vertex distances (the median by default),
    read on all of A's points at the end. more: further sets of starts, each run the same way
    (and its fit kept where its residual is lower) unless the best fit so far already has a
    residual below `enough`. keep 0.5, share 0.4: the motion that
    brings the largest piece of A onto B (a torso, where the limbs are posed otherwise)."""
    rounds = tuple(map(tuple, DEFAULTS.partial.rigid_rounds if rounds is None else rounds))
    tree_b = cKDTree(X_b)
    normals_b, spacing_b = normals_of(X_b, tree_b), vertex_spacing(X_b, tree_b)
    order = np.random.default_rng(0).permutation(len(X_a))
    args = (X_a, tree_b, normals_b, order, rounds, spacing_b, keep, share)
    fit = _rounds(starts, *args)
    for further in more:
        if enough is not None and fit.residual < enough:
            break
        other = _rounds(further, *args)
        fit = other if other.residual < fit.residual else fit
    return fit


def _rounds(starts, X_a, tree_b, normals_b, order, rounds, spacing_b, keep, share) -> RigidFit:
    R, t, names = surviving_starts(starts, X_a, tree_b, normals_b, order, rounds, keep, share)
    return fit_from(R[0], t[0], names[0], X_a, tree_b, spacing_b, share)


def surviving_starts(starts: dict, X_a, tree_b, normals_b, order, rounds, keep, share):
    """(R (S, 3, 3), t (S, 3), names): the motions that the starts {name: (R, t)} end at after
    register_part's rounds (points, iterations, kept), best first: each round runs the batched
    ICP (trimmed to `keep`) from every remaining start on that many points of X_a in `order`
    and keeps the `kept` with the least `share` quantile of their distances."""
    names = list(starts)
    R = np.stack([np.asarray(starts[k][0], float) for k in names])
    t = np.stack([np.asarray(starts[k][1], float) for k in names])
    for points, iters, kept in rounds:  # all remaining starts in one batched ICP
        R, t, dist = icp(X_a[order[:points]], tree_b, R, t, normals_b, iters=iters, keep=keep)
        best = np.argsort(np.quantile(dist, share, axis=1), kind="stable")[:kept]
        R, t, names = R[best], t[best], [names[i] for i in best]
    return R, t, names


def fit_from(R: np.ndarray, t: np.ndarray, start: str, X_a: np.ndarray, tree_b: cKDTree, spacing_b: float,
             share: float = 0.5) -> RigidFit:
    """The RigidFit of the motion (R, t) of the points X_a onto the vertices of B in tree_b (B's
    vertex spacing spacing_b): nearest vertices, distances in spacings, their `share` quantile."""
    dist, idx = tree_b.query(X_a @ R.T + t)
    dist = dist / max(spacing_b, 1e-300)
    return RigidFit(R=R, t=t, residual=float(np.quantile(dist, share)), start=start, nearest=idx, distances=dist)


def cube_rotations() -> np.ndarray:
    """(24, 3, 3) the proper rotations that map the coordinate axes onto signed coordinate axes
    (the cube's rotations)."""
    out = []
    for perm in ((0, 1, 2), (1, 2, 0), (2, 0, 1), (0, 2, 1), (2, 1, 0), (1, 0, 2)):
        for signs in np.array(np.meshgrid([1, -1], [1, -1], [1, -1])).T.reshape(-1, 3):
            R = np.zeros((3, 3))
            R[np.arange(3), perm] = signs
            if np.linalg.det(R) > 0:
                out.append(R)
    return np.stack(out)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3, 3) a proper rotation drawn uniformly from rng (QR of a Gaussian matrix, signs fixed)."""
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def uniform_rotations(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3, 3) proper rotations drawn uniformly (random_rotation), seeded."""
    rng = np.random.default_rng(seed)
    return np.stack([random_rotation(rng) for _ in range(n)])


def rotation_grid(extra: int = 72) -> np.ndarray:
    """(24 + extra, 3, 3) ICP start rotations: the cube's 24 (cube_rotations) and `extra` drawn
    uniformly with a fixed seed; the cube's alone leave motions up to about 60 degrees from the
    nearest start, from where ICP on a part can settle elsewhere."""
    return np.concatenate([cube_rotations(), uniform_rotations(extra)])


def consensus_fit(X_a: np.ndarray, Y_a: np.ndarray, rng: np.random.Generator, trials: int = 400,
                  inlier: float = 0.1, sample: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """(R, t): the motion most of the pairs (X_a[i], Y_a[i]) (n, 3) agree with (RANSAC): motions
    through 3 random pairs, each scored by the pairs it brings within `inlier` times A's RMS
    radius of their targets (on a sample of `sample` pairs), the best refitted on its agreeing
    pairs. A map right on a part of A gives that part's motion, where one Kabsch fit of all
    pairs is pulled off by the wrong ones."""
    n = len(X_a)
    idx = rng.choice(n, size=min(sample, n), replace=False)
    Xs, Ys = X_a[idx], Y_a[idx]
    tol = inlier * float(np.sqrt(((X_a - X_a.mean(0)) ** 2).sum(1).mean()))
    best, best_count = None, -1
    for _ in range(trials):
        three = rng.choice(len(Xs), size=3, replace=False)
        R, t = kabsch(Xs[three], Ys[three])
        count = int((np.linalg.norm(Xs @ R.T + t - Ys, axis=1) < tol).sum())
        if count > best_count:
            best, best_count = (R, t), count
    R, t = best
    agree = np.linalg.norm(X_a @ R.T + t - Y_a, axis=1) < tol
    return kabsch(X_a[agree], Y_a[agree]) if agree.sum() >= 3 else best


def map_starts(X_a: np.ndarray, X_b: np.ndarray, p2p_ab: np.ndarray, mass_a: np.ndarray | None = None,
               same_frame: bool = True, seed: int = 0) -> dict:
    """ICP starts {name: (R, t)}: the motion that fits the map p2p_ab (A's points onto the points
    of B it sends them to, weighted by mass_a), the motion most of the map agrees with
    (consensus_fit) and, with same_frame, no motion (the files' own frame, as a scan and its
    model often share)."""
    Y_a = X_b[p2p_ab]
    starts = {"map": kabsch(X_a, Y_a, mass_a),
              "consensus": consensus_fit(X_a, Y_a, np.random.default_rng(seed))}
    if same_frame:
        starts["frame"] = (np.eye(3), np.zeros(3))
    return starts


def turn_starts(X_a: np.ndarray, X_b: np.ndarray, p2p_ab: np.ndarray) -> dict:
    """ICP starts {"turn{i}{m|b}": (R, t)}: each rotation of rotation_grid about A's centroid, put
    at the centroid of the points the map p2p_ab sends A to (m) and at B's (b): a map wrong over
    most of A still tells roughly where it lies."""
    c_a, starts = X_a.mean(0), {}
    for i, R in enumerate(rotation_grid()):
        for tag, c in (("m", X_b[p2p_ab].mean(0)), ("b", X_b.mean(0))):
            starts[f"turn{i}{tag}"] = (R, c - R @ c_a)
    return starts


def position_starts(X_a: np.ndarray, X_b: np.ndarray, count: int = 16, radius: float = 1.0) -> dict:
    """ICP starts {"at{j}r{i}": (R, t)}: each of the cube's rotations about A's centroid, put at
    each of `count` places over B: the centroid of B's vertices within `radius` times A's RMS
    radius of one of B's farthest points (the middle of a region of A's size). A piece that lies
    on B far from both A's map's targets and B's centroid (turn_starts) starts near it from one."""
    c_a = X_a.mean(0)
    size = float(np.sqrt(((X_a - c_a) ** 2).sum(1).mean())) or 1.0
    tree_b = cKDTree(X_b)
    places = [X_b[tree_b.query_ball_point(p, radius * size)].mean(0)
              for p in X_b[farthest_points(X_b, count)]]
    return {f"at{j}r{i}": (R, c - R @ c_a) for i, R in enumerate(cube_rotations()) for j, c in enumerate(places)}


def vertex_spacing(X: np.ndarray, tree: cKDTree | None = None) -> float:
    """The mean distance from a point of X (n, 3) to its nearest other point (a mesh's or a
    point cloud's sampling step); tree: a cKDTree of X, if one is built already."""
    tree = cKDTree(X) if tree is None else tree
    return float(tree.query(X, k=2)[0][:, 1].mean())
