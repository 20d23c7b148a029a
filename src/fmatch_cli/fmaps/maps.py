"""Point maps and functional maps, with no n x n matrix anywhere.

Conventions: p2p_ab (n_a,) gives for each vertex of A a vertex of B. C_ba (k, k) takes
coefficients on B to A; the point map p2p_ab induces C_ba = Phi_a^+ Pi_ab Phi_b, and is
recovered from C_ba by nearest neighbours of the rows of Phi_a C_ba among those of Phi_b.
"""
from __future__ import annotations

import numpy as np
import torch

from ..nn.fmap_solver import _RowSolve
from ..settings import DEFAULTS


def _chunk(n_cols: int, budget: int = 1 << 22) -> int:
    """Rows per chunk so that a (rows, n_cols) float32 block stays near 16 MB (cache-friendly)."""
    return max(1, min(4096, budget // max(n_cols, 1)))


def nn_query(query: torch.Tensor, database: torch.Tensor, chunk: int | None = None) -> torch.Tensor:
    """For each row of query (n_q, d), the index of its nearest row of database (n_d, d)."""
    d2 = (database * database).sum(1)
    db_t = database.T.contiguous()
    out = torch.empty(query.shape[0], dtype=torch.long, device=query.device)
    chunk = chunk or _chunk(database.shape[0])
    for s in range(0, query.shape[0], chunk):  # |b|^2 - 2 q.b in one pass (|q|^2 is constant)
        out[s:s + chunk] = torch.addmm(d2, query[s:s + chunk], db_t, alpha=-2).argmin(1)
    return out


def _distance_blocks(points_a: torch.Tensor, points_b: torch.Tensor, chunk: int | None = None):
    """Yields (start, D) for consecutive blocks of rows of A: D (rows, n_b) the squared
    distances |a - b|^2, one product of the augmented rows [a, |a|^2, 1] and columns
    [-2b, 1, |b|^2]."""
    one_a, one_b = points_a.new_ones(points_a.shape[0], 1), points_b.new_ones(points_b.shape[0], 1)
    aug_a = torch.cat([points_a, (points_a * points_a).sum(1, keepdim=True), one_a], 1)
    aug_b_t = torch.cat([-2 * points_b, one_b, (points_b * points_b).sum(1, keepdim=True)], 1).T.contiguous()
    chunk = chunk or _chunk(points_b.shape[0])
    for s in range(0, points_a.shape[0], chunk):
        yield s, aug_a[s:s + chunk] @ aug_b_t


class _ColumnMinimum:
    """Running minimum of each column over blocks of rows: for each b (n_b,), its nearest a
    (`index`) and the squared distance to it (`value`)."""

    def __init__(self, n_b: int, like: torch.Tensor):
        self.value = like.new_full((n_b,), float("inf"))
        self.index = torch.zeros(n_b, dtype=torch.long, device=like.device)

    def update(self, D: torch.Tensor, start: int):
        v, i = D.min(0)
        closer = v < self.value
        self.value = torch.where(closer, v, self.value)
        self.index = torch.where(closer, i + start, self.index)


def nn_query_both(points_a: torch.Tensor, points_b: torch.Tensor, chunk: int | None = None):
    """Nearest neighbours both ways between point sets (n_a, d) and (n_b, d) in one pass over
    their distances: (p2p_ab (n_a,), the nearest b of each a; p2p_ba (n_b,), the nearest a of
    each b). Chunked over A (_distance_blocks)."""
    p2p_ab = torch.empty(points_a.shape[0], dtype=torch.long, device=points_a.device)
    col = _ColumnMinimum(points_b.shape[0], points_a)
    for s, D in _distance_blocks(points_a, points_b, chunk):
        p2p_ab[s:s + D.shape[0]] = D.argmin(1)
        col.update(D, s)
    return p2p_ab, col.index


def candidate_pairs(points_a: torch.Tensor, points_b: torch.Tensor, k_nn: int = 32, chunk: int | None = None):
    """(rows, cols, d2): each a's k_nn nearest b, and each b's nearest a where that pair is
    not among them already, with squared distances, from one chunked pass over the distances
    (as nn_query_both). Every a and every b has a candidate."""
    n_a, n_b = points_a.shape[0], points_b.shape[0]
    k_nn = min(k_nn, n_b)
    row_d, row_j = [], []
    col = _ColumnMinimum(n_b, points_a)
    for s, D in _distance_blocks(points_a, points_b, chunk):
        d, j = torch.topk(D, k_nn, dim=1, largest=False)
        row_d.append(d), row_j.append(j)
        col.update(D, s)
    rows = torch.arange(n_a, device=points_a.device).repeat_interleave(k_nn)
    cols, d2 = torch.cat(row_j).reshape(-1), torch.cat(row_d).reshape(-1)
    all_b = torch.arange(n_b, device=points_a.device)
    new = ~torch.isin(col.index * n_b + all_b, rows * n_b + cols)
    return (torch.cat([rows, col.index[new]]), torch.cat([cols, all_b[new]]),
            torch.cat([d2, col.value[new]]).clamp(min=0))


def _scatter_lse(x: torch.Tensor, index: torch.Tensor, n: int) -> torch.Tensor:
    """log sum exp of x over the entries of each index value (n,)."""
    m = x.new_full((n,), float("-inf")).scatter_reduce(0, index, x, "amax")
    m = torch.where(torch.isfinite(m), m, torch.zeros_like(m))
    return m + torch.log(x.new_zeros(n).index_add_(0, index, torch.exp(x - m[index])))


def _scatter_argmax(x: torch.Tensor, index: torch.Tensor, other: torch.Tensor, n: int) -> torch.Tensor:
    """For each index value, the `other` of its entry with the largest x."""
    m = x.new_full((n,), float("-inf")).scatter_reduce(0, index, x, "amax")
    top = x >= m[index]
    out = torch.zeros(n, dtype=torch.long, device=x.device)
    out[index[top]] = other[top]
    return out


def sinkhorn_maps(points_a: torch.Tensor, points_b: torch.Tensor, mass_a: torch.Tensor, mass_b: torch.Tensor,
                  eps_scale: float = DEFAULTS.refine.transport_eps, iters: int = DEFAULTS.refine.transport_iters, k_nn: int = 32):
    """(p2p_ab, p2p_ba): the largest entry of each row and each column of the entropic optimal
    transport plan between A and B (marginals: the vertex areas) for the cost |a - b|^2,
    restricted to candidate pairs (candidate_pairs). Unlike nearest neighbours, the plan
    spreads A's area evenly over B, so many vertices of A cannot pile onto one of B. The
    entropy is eps_scale times the median squared distance from a point of A to its nearest
    b; log-domain iterations, O((n_a + n_b) k_nn) memory."""
    n_a, n_b = points_a.shape[0], points_b.shape[0]
    rows, cols, d2 = candidate_pairs(points_a, points_b, k_nn)
    nearest = d2.new_full((n_a,), float("inf")).scatter_reduce(0, rows, d2, "amin")
    eps = eps_scale * float(nearest.median()) + 1e-12
    cost = d2 / eps
    # per entry, the log marginal of its column (row) less its cost: fixed over the iterations
    bias_b = torch.log(mass_b / mass_b.sum())[cols] - cost
    bias_a = torch.log(mass_a / mass_a.sum())[rows] - cost
    g = d2.new_zeros(n_b)
    for _ in range(iters):
        f = -_scatter_lse(g[cols] + bias_b, rows, n_a)
        g = -_scatter_lse(f[rows] + bias_a, cols, n_b)
    p2p_ab = _scatter_argmax(g[cols] + bias_b, rows, cols, n_a)
    p2p_ba = _scatter_argmax(f[rows] + bias_a, cols, rows, n_b)
    return p2p_ab, p2p_ba


def feature_p2p(F_a: torch.Tensor, F_b: torch.Tensor, chunk: int | None = None) -> torch.Tensor:
    """p2p_ab by maximum cosine similarity of features."""
    F_a, F_b = joint_span(torch.nn.functional.normalize(F_a, dim=-1), torch.nn.functional.normalize(F_b, dim=-1))
    out = torch.empty(F_a.shape[0], dtype=torch.long, device=F_a.device)
    chunk = chunk or _chunk(F_b.shape[0])
    for s in range(0, F_a.shape[0], chunk):
        out[s:s + chunk] = (F_a[s:s + chunk] @ F_b.T).argmax(1)
    return out


def feature_embedding(F_a: torch.Tensor, F_b: torch.Tensor, dims: int = 32, weight: float = 6.0):
    """Both shapes' L2-normalised features (n_a, c), (n_b, c) projected on their joint `dims`
    leading principal axes and scaled by `weight`: (n_a, d), (n_b, d) coordinates that a
    refinement appends to the spectral embedding. Distances are those of the normalised
    features (times weight) when dims >= c; deterministic (eigh of the c x c covariance)."""
    F_a = torch.nn.functional.normalize(F_a, dim=-1)
    F_b = torch.nn.functional.normalize(F_b, dim=-1)
    mu = (F_a.sum(0) + F_b.sum(0)) / (F_a.shape[0] + F_b.shape[0])
    F_a.sub_(mu), F_b.sub_(mu)                                   # in place: normalize made copies
    _, V = torch.linalg.eigh(F_a.T @ F_a + F_b.T @ F_b)          # ascending eigenvalues
    V = V[:, -min(dims, V.shape[1]):] * weight
    return F_a @ V, F_b @ V


def joint_span(points_a: torch.Tensor, points_b: torch.Tensor, rel_tol: float = 1e-6, gap: float = 1e-2,
               keep: float = 0.75):
    """Both point sets (n_a, d), (n_b, d) in coordinates of the subspace their rows span
    (eigenvalues of their joint second moment above rel_tol times the largest), where that
    subspace is clearly one (every other eigenvalue under `gap` times the smallest kept) of
    under `keep` * d dimensions; else as they are. Every dot product and distance between the
    points is kept (up to rounding), and a search over them costs rank / d of the full one.
    Network features span at most the output layer's input width plus one (256 channels from
    128 hidden)."""
    d = points_a.shape[1]
    w, V = torch.linalg.eigh((points_a.T @ points_a + points_b.T @ points_b).double())  # ascending
    kept = w > rel_tol * float(w[-1].clamp(min=1e-30))
    r = int(kept.sum())
    if r == 0 or r >= keep * d or float(w[-r - 1]) > gap * float(w[-r]):
        return points_a, points_b
    V = V[:, kept].to(points_a.dtype)
    return points_a @ V, points_b @ V


def searches_subset(n_b: int, faces_b, max_targets: int) -> bool:
    """Whether searches into B run over a subset and descend over B's faces: B is larger than
    max_targets and has faces."""
    return faces_b is not None and n_b > max_targets


def target_subset(n_b: int, faces_b, max_targets: int) -> torch.Tensor | None:
    """The fixed random subset (max_targets,) of B's vertices that such searches start from;
    None: search all of B."""
    if not searches_subset(n_b, faces_b, max_targets):
        return None
    return torch.randperm(n_b, generator=torch.Generator().manual_seed(0))[:max_targets]


def fmap_to_p2p(C_ba: torch.Tensor, evecs_a: torch.Tensor, evecs_b: torch.Tensor, faces_b=None,
                max_targets: int = DEFAULTS.refine.max_targets, nbrs: torch.Tensor | None = None,
                emb_a: torch.Tensor | None = None, emb_b: torch.Tensor | None = None) -> torch.Tensor:
    """p2p_ab from C_ba: Pi_ab Phi_b = Phi_a C_ba, so vertex a goes to the vertex b whose
    spectral embedding Phi_b[b] is nearest to (Phi_a C_ba)[a].

    emb_a (n_a, d), emb_b (n_b, d): optional per-vertex coordinates appended to both
    embeddings (a joint spectral and feature search).
    For B larger than max_targets (with faces_b given), the search runs over a random subset
    of B and each match then descends greedily over B's edges to a local nearest vertex
    (nbrs: B's `neighbours` table, when the caller has it already).
    """
    query, base = spectral_points(C_ba, evecs_a, evecs_b, emb_a, emb_b)
    return search(query, base, faces_b, max_targets, nbrs)


def spectral_points(C_ba, evecs_a, evecs_b, emb_a=None, emb_b=None):
    """The points whose nearest neighbours give the maps of C_ba (k, k): Phi_a C_ba (n_a, k)
    and Phi_b (n_b, k), each joined by its emb (n, d) when given."""
    k = C_ba.shape[0]
    query, base = evecs_a[:, :k] @ C_ba, evecs_b[:, :k]
    if emb_a is not None:
        query, base = torch.cat([query, emb_a], 1), torch.cat([base, emb_b], 1)
    return query, base


def search(query, base, faces_b=None, max_targets: int = DEFAULTS.refine.max_targets, nbrs=None) -> torch.Tensor:
    """Nearest row of base (n_b, d) for each row of query; for a base larger than max_targets
    (with faces_b), over a fixed random subset, then a greedy descent over B's edges."""
    n_b = base.shape[0]
    sub = target_subset(n_b, faces_b, max_targets)
    if sub is None:
        return nn_query(query, base)
    sub = sub.to(base.device)
    start = sub[nn_query(query, base[sub])]
    if nbrs is None:
        nbrs = neighbours(faces_b, n_b)
    return greedy_descent(query, base, start, nbrs.to(base.device))


def neighbours(faces, n: int) -> torch.Tensor:
    """(n, 1 + max_degree): each vertex itself, then its neighbours (padded with itself)."""
    from ..io.mesh import unique_edges

    e = torch.as_tensor(unique_edges(np.asarray(faces, dtype=np.int64), n)[0])
    key = torch.unique(torch.cat([e[:, 0] * n + e[:, 1], e[:, 1] * n + e[:, 0]]))  # sorted, as (i, j)
    e = torch.stack([key // n, key % n], 1)
    deg = torch.bincount(e[:, 0], minlength=n)
    width = int(deg.max()) if len(e) else 1
    slot = torch.arange(len(e)) - torch.repeat_interleave(torch.cumsum(deg, 0) - deg, deg)
    nb = torch.arange(n)[:, None].repeat(1, width)
    nb[e[:, 0], slot] = e[:, 1]
    return torch.cat([torch.arange(n)[:, None], nb], 1)


def greedy_descent(query, base, start, nbrs, max_iter: int = 100, chunk: int = 8192) -> torch.Tensor:
    """Move each match to its neighbour nearest to the query until none is nearer. Only the
    matches that moved in the last round are examined again."""
    cur = start.clone()
    b2 = (base * base).sum(1)
    for s in range(0, query.shape[0], chunk):
        rows = torch.arange(s, min(s + chunk, query.shape[0]), device=query.device)
        c = cur[rows]
        for _ in range(max_iter):
            cand = nbrs[c]                                              # (m, width)
            d = b2[cand] - 2 * torch.bmm(base[cand], query[rows][:, :, None]).squeeze(2)
            nxt = cand.gather(1, d.argmin(1, keepdim=True)).squeeze(1)
            moved = nxt != c
            cur[rows] = nxt
            if not bool(moved.any()):
                break
            rows, c = rows[moved], nxt[moved]
    return cur


def p2p_to_fmap(p2p_ab: torch.Tensor, evecs_trans_a: torch.Tensor, evecs_b: torch.Tensor) -> torch.Tensor:
    """C_ba = Phi_a^+ Pi_ab Phi_b (k_a, k_b) for a hard map p2p_ab."""
    return evecs_trans_a @ evecs_b[p2p_ab]


def laplacian_fmap(desc_a, desc_b, evals_a, evals_b, evecs_trans_a, evecs_trans_b, k: int,
                   mu: float = 1e-3) -> torch.Tensor:
    """C_ab (k, k) from descriptors with Laplacian commutativity:
    min ||C A_a - A_b||^2 + mu sum_ij (lambda_b,i - lambda_a,j)^2 C_ij^2 (row-wise closed form)."""
    A_a = evecs_trans_a[:k] @ desc_a
    A_b = evecs_trans_b[:k] @ desc_b
    ea, eb = evals_a[:k], evals_b[:k]
    scale = torch.maximum(ea.max(), eb.max()).clamp(min=1e-12)
    mask = ((eb[:, None] - ea[None, :]) / scale) ** 2
    S = A_a @ A_a.T
    S = S + 1e-8 * S.diagonal().mean() * torch.eye(k, dtype=S.dtype, device=S.device)
    return _RowSolve.apply(S, mask, A_b @ A_a.T, torch.tensor(mu * float(S.diagonal().mean()), dtype=S.dtype))


def zoomout(C_ba: torch.Tensor, evecs_a, evecs_b, evecs_trans_a, k_final: int, step: int = 5,
            faces_b=None, max_targets: int = DEFAULTS.refine.max_targets, emb_a=None, emb_b=None):
    """ZoomOut (Melzi et al. 2019): alternate p2p and fmap while growing k. Returns (p2p_ab, C_ba).
    faces_b, max_targets, emb_a, emb_b: as fmap_to_p2p (a large B; extra coordinates in every search)."""
    k = C_ba.shape[0]
    n_b = evecs_b.shape[0]
    nbrs = neighbours(faces_b, n_b) if searches_subset(n_b, faces_b, max_targets) else None
    p2p = fmap_to_p2p(C_ba, evecs_a, evecs_b, faces_b, max_targets, nbrs, emb_a, emb_b)
    while k < k_final:
        k = min(k + step, k_final)
        C_ba = p2p_to_fmap(p2p, evecs_trans_a[:k], evecs_b[:, :k])
        p2p = fmap_to_p2p(C_ba, evecs_a, evecs_b, faces_b, max_targets, nbrs, emb_a, emb_b)
    return p2p, C_ba


def zoomout_both(p2p_ab, p2p_ba, evecs_a, evecs_b, evecs_trans_a, evecs_trans_b, k_start: int, k_final: int,
                 step: int = 80, faces_a=None, faces_b=None, max_targets: int = DEFAULTS.refine.max_targets,
                 emb_a=None, emb_b=None, mass_a=None, mass_b=None, transport_every: bool = False,
                 transport=(DEFAULTS.refine.transport_eps, DEFAULTS.refine.transport_iters)):
    """Bidirectional ZoomOut from both point maps. At each size k (k_start, k_start + step, ...,
    k_final) the maps' functional maps, C_ba from p2p_ab and C_ab from p2p_ba, are averaged to
    C_ba = (C_ba + C_ab^T) / 2 (on an isometry both are orthogonal and C_ab = C_ba^T), and the
    two point maps are the nearest neighbours both ways between Phi_a C_ba and Phi_b (joined by
    emb_a, emb_b): one pass over their distances (nn_query_both), or, where a shape is larger
    than max_targets (faces given), a subset search with descent over its edges each way.
    mass_a, mass_b (vertex areas): given, the final maps are read from the entropic transport
    plan between the final points (sinkhorn_maps) instead of nearest neighbours (not for
    shapes over max_targets); with transport_every, the maps at every size are (Sinkhorn
    ZoomOut: each functional map is fitted to maps that spread A's area evenly over B).
    transport: the plan's (eps_scale, iters) (sinkhorn_maps).
    Returns (p2p_ab, p2p_ba, C_ba (k_final, k_final))."""
    n_a, n_b = evecs_a.shape[0], evecs_b.shape[0]
    large_a, large_b = searches_subset(n_a, faces_a, max_targets), searches_subset(n_b, faces_b, max_targets)
    nbrs_a = neighbours(faces_a, n_a) if large_a else None
    nbrs_b = neighbours(faces_b, n_b) if large_b else None
    k = min(k_start, k_final)
    while True:
        C_ba = 0.5 * (p2p_to_fmap(p2p_ab, evecs_trans_a[:k], evecs_b[:, :k])
                      + p2p_to_fmap(p2p_ba, evecs_trans_b[:k], evecs_a[:, :k]).T)
        points_a, points_b = spectral_points(C_ba, evecs_a, evecs_b, emb_a, emb_b)
        if large_a or large_b:
            p2p_ab = search(points_a, points_b, faces_b, max_targets, nbrs_b)
            p2p_ba = search(points_b, points_a, faces_a, max_targets, nbrs_a)
        elif mass_a is not None and (k >= k_final or transport_every):
            p2p_ab, p2p_ba = sinkhorn_maps(points_a, points_b, mass_a, mass_b, *transport)
        else:
            p2p_ab, p2p_ba = nn_query_both(points_a, points_b)
        if k >= k_final:
            return p2p_ab, p2p_ba, C_ba
        k = min(k + step, k_final)


def to_original(p2p_clean: np.ndarray, mesh_a, mesh_b) -> np.ndarray:
    """Map on cleaned vertices -> map on the users' original vertices of A into B."""
    return mesh_b.kept[np.asarray(p2p_clean)[mesh_a.to_cleaned]].astype(np.int64)
