"""Point maps and functional maps, with no n x n matrix anywhere.

Conventions: p2p_ab (n_a,) gives for each vertex of A a vertex of B. C_ba (k, k) takes
coefficients on B to A; the point map p2p_ab induces C_ba = Phi_a^+ Pi_ab Phi_b, and is
recovered from C_ba by nearest neighbours of the rows of Phi_a C_ba among those of Phi_b.
"""
from __future__ import annotations

import numpy as np
import torch

from .nn.fmap_solver import _RowSolve


def nn_query(query: torch.Tensor, database: torch.Tensor, chunk: int = 2048) -> torch.Tensor:
    """For each row of query (n_q, d), the index of its nearest row of database (n_d, d)."""
    d2 = (database * database).sum(1)
    out = torch.empty(query.shape[0], dtype=torch.long, device=query.device)
    for s in range(0, query.shape[0], chunk):
        q = query[s:s + chunk]
        out[s:s + chunk] = (d2[None, :] - 2 * q @ database.T).argmin(1)
    return out


def feature_p2p(F_a: torch.Tensor, F_b: torch.Tensor, chunk: int = 2048) -> torch.Tensor:
    """p2p_ab by maximum cosine similarity of features."""
    F_a = torch.nn.functional.normalize(F_a, dim=-1)
    F_b = torch.nn.functional.normalize(F_b, dim=-1)
    out = torch.empty(F_a.shape[0], dtype=torch.long, device=F_a.device)
    for s in range(0, F_a.shape[0], chunk):
        out[s:s + chunk] = (F_a[s:s + chunk] @ F_b.T).argmax(1)
    return out


def soft_spectral_map(F_a, F_b, evecs_b, tau=0.07, chunk: int = 1024, targets=None) -> torch.Tensor:
    """Pi_ab Phi_b (n_a, k): the soft map's image of B's basis, one chunk of A rows at a time.

    targets: optional subset of B's vertices (indices) to which the soft map is restricted.
    """
    F_a = torch.nn.functional.normalize(F_a, dim=-1)
    Fb = torch.nn.functional.normalize(F_b if targets is None else F_b[targets], dim=-1)
    Eb = evecs_b if targets is None else evecs_b[targets]
    out = torch.empty(F_a.shape[0], Eb.shape[1], dtype=Eb.dtype, device=Eb.device)
    for s in range(0, F_a.shape[0], chunk):
        out[s:s + chunk] = torch.softmax(F_a[s:s + chunk] @ Fb.T / tau, dim=1) @ Eb
    return out


def fmap_to_p2p(C_ba: torch.Tensor, evecs_a: torch.Tensor, evecs_b: torch.Tensor) -> torch.Tensor:
    """p2p_ab from C_ba: Pi_ab Phi_b = Phi_a C_ba, so vertex a goes to the vertex b whose
    spectral embedding Phi_b[b] is nearest to (Phi_a C_ba)[a]."""
    k = C_ba.shape[0]
    return nn_query(evecs_a[:, :k] @ C_ba, evecs_b[:, :k])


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


def zoomout(C_ba: torch.Tensor, evecs_a, evecs_b, evecs_trans_a, k_final: int, step: int = 5):
    """ZoomOut (Melzi et al. 2019): alternate p2p and fmap while growing k. Returns (p2p_ab, C_ba)."""
    k = C_ba.shape[0]
    p2p = fmap_to_p2p(C_ba, evecs_a, evecs_b)
    while k < k_final:
        k = min(k + step, k_final)
        C_ba = p2p_to_fmap(p2p, evecs_trans_a[:k], evecs_b[:, :k])
        p2p = fmap_to_p2p(C_ba, evecs_a, evecs_b)
    return p2p, C_ba


def to_original(p2p_clean: np.ndarray, mesh_a, mesh_b) -> np.ndarray:
    """Map on cleaned vertices -> map on the users' original vertices of A into B."""
    return mesh_b.kept[np.asarray(p2p_clean)[mesh_a.to_cleaned]].astype(np.int64)
