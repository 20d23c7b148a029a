"""The unsupervised losses of the paper (METHOD.md section 5) and their sampled estimates.

Map directions: C_xy (k, k) takes coefficients on X to Y; Pi_yx (n_y, n_x) is a soft
point map whose row i is a distribution over vertices of X for vertex i of Y, and its
functional map is C^Pi_xy = Phi_y^+ Pi_yx Phi_x.

Sampled estimate (training and TTA): the soft maps are formed on s random vertices of
each shape, drawn with probability p_i proportional to their leverage m_i |Phi[i]|^2 (the
rows a least-squares fit in the basis depends on most). Phi^+ on a sample S is the weighted
least-squares pseudo-inverse P_S = (Phi_S^T W_S Phi_S)^-1 Phi_S^T W_S (k, s), W = M / p,
so that P_S Phi_S = I exactly: an ideal (one-hot) soft map still gives C^Pi = I and
C^Pi = C for the true map. A softmax over sampled columns adds -log p_j to their logits,
so that each sample stands for the 1 / p_j vertices it represents, as in the dense softmax.
Measured (800 of ~5k vertices, k=200): the condition number of Phi_S^T W_S Phi_S is 9-33 on
FAUST_r and SMAL_r shapes; uniform sampling with W = M gave 60-1700 on FAUST_r and up to
1e8 on SMAL_r, whose triangle areas vary 13000-fold (fine-tuning on SMAL_r diverged).
Measured trade-off: with the columns sampled too, the contrastive term reads low (~40% on
locally discriminative features, as neighbours drop out of the softmax). Sampling rows
only, with softmaxes over all columns, is closer to the dense value but cost 1.4x per step
and, fine-tuning the shipped model, made its validation error worse (8.9 -> 11.9 in 600
steps) where this estimate kept improving it; so this one stays.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..spectral.basis import partial_count

TAU = 0.07
DEFAULT_WEIGHTS = dict(bij=1.0, orth=1.0, couple=1.0, contrast=10.0, dirichlet=0.0)


def frob2(a: torch.Tensor) -> torch.Tensor:
    return (a * a).sum()


def bijectivity(C_xy, C_yx):
    I = torch.eye(C_xy.shape[0], dtype=C_xy.dtype, device=C_xy.device)
    return frob2(C_xy @ C_yx - I) + frob2(C_yx @ C_xy - I)


def orthogonality(C_xy, C_yx):
    """||C^T C - I||^2 in both directions (a partial shape's target is in pair_loss)."""
    I = torch.eye(C_xy.shape[0], dtype=C_xy.dtype, device=C_xy.device)
    return frob2(C_xy.T @ C_xy - I) + frob2(C_yx.T @ C_yx - I)


def soft_map(F_a: torch.Tensor, F_b: torch.Tensor, tau: float = TAU,
             bias_b: torch.Tensor | None = None) -> torch.Tensor:
    """Pi_ab (n_a, n_b) = row-softmax(F_a F_b^T / tau + bias_b) of L2-normalised features:
    each vertex of A over vertices of B (bias_b (n_b,): a sample's log importance weights)."""
    logits = normalize(F_a) @ normalize(F_b).T / tau
    return torch.softmax(logits if bias_b is None else logits + bias_b, dim=1)


def normalize(F: torch.Tensor) -> torch.Tensor:
    """Per-vertex L2 normalisation (n, c)."""
    return torch.nn.functional.normalize(F, dim=-1)


def coupling(C_xy, C_yx, Cpi_xy, Cpi_yx):
    return frob2(C_xy - Cpi_xy) + frob2(C_yx - Cpi_yx)


def contrastive(Cpi_xx, Cpi_yy):
    I = torch.eye(Cpi_xx.shape[0], dtype=Cpi_xx.dtype, device=Cpi_xx.device)
    return frob2(Cpi_xx - I) + frob2(Cpi_yy - I)


def dirichlet(Pi_yx, xyz_x, W_y):
    """Smoothness of the soft map: trace((Pi_yx X)^T W_y (Pi_yx X)) with W_y the stiffness."""
    mapped = Pi_yx @ xyz_x
    return (mapped * (W_y @ mapped)).sum()


def partial_diag(k: int, area_ratio: float) -> torch.Tensor:
    """Diagonal target (k,) of C^T C for a partial shape of `area_ratio` times the full
    shape's area: by Weyl's law its first k eigenfunctions reach about k * area_ratio of
    the full shape's (the slope of Rodola et al. 2017); 1 there, 0 beyond."""
    d = torch.zeros(k)
    d[:partial_count(k, area_ratio)] = 1.0
    return d


@dataclass
class Sample:
    """A vertex sample of one shape: idx (s,), evecs (s, k) = Phi[idx], pinv (k, s) = P_S,
    bias (s,) = -log p of each sampled vertex (None: all vertices, no weights)."""

    idx: torch.Tensor
    evecs: torch.Tensor
    pinv: torch.Tensor
    bias: torch.Tensor | None = None


def sample_shape(ops, s: int, generator=None) -> Sample:
    """s vertices drawn by leverage (all when s >= n) and the weighted least-squares
    pseudo-inverse on them (module docstring)."""
    n = ops.n
    if s >= n:
        idx = torch.arange(n, device=ops.mass.device)
        return Sample(idx, ops.evecs, ops.evecs_trans)
    p = (ops.leverage / ops.leverage.sum()).clamp_min(1e-12)          # (n,) draw probabilities
    idx = torch.multinomial(p.cpu(), s, replacement=False, generator=generator).to(ops.mass.device)
    ev = ops.evecs[idx]
    w = ops.mass[idx] / p[idx]
    w = w / w.mean()
    G = ev.T @ (w[:, None] * ev)
    k = G.shape[0]
    G = G + 1e-6 * torch.eye(k, dtype=G.dtype, device=G.device) * G.diagonal().mean()
    pinv = torch.linalg.solve(G, (w[:, None] * ev).T)
    return Sample(idx, ev, pinv, -torch.log(p[idx]))


def pair_loss(F_x, F_y, C_xy, C_yx, smp_x: Sample, smp_y: Sample, weights=None, tau=TAU,
              partial_y: torch.Tensor | None = None, ops_x=None, ops_y=None):
    """Total loss and its terms for one pair (features (n, c) on all vertices).

    partial_y: diagonal target (k,) when Y is a partial shape (orthogonality of C_xy
    only on the part of X's spectrum Y covers); bijectivity then only on that block.
    ops_x, ops_y: the shapes' ShapeOps, needed for the Dirichlet term (all of Y's rows,
    Y's stiffness; costs n_y x s).
    """
    w = dict(DEFAULT_WEIGHTS, **(weights or {}))
    fx, fy = F_x[smp_x.idx], F_y[smp_y.idx]
    Pi_yx = soft_map(fy, fx, tau, smp_x.bias)
    Pi_xy = soft_map(fx, fy, tau, smp_y.bias)
    Cpi_xy = smp_y.pinv @ (Pi_yx @ smp_x.evecs)
    Cpi_yx = smp_x.pinv @ (Pi_xy @ smp_y.evecs)
    Cpi_xx = smp_x.pinv @ (soft_map(fx, fx, tau, smp_x.bias) @ smp_x.evecs)
    Cpi_yy = smp_y.pinv @ (soft_map(fy, fy, tau, smp_y.bias) @ smp_y.evecs)
    terms = {}
    if partial_y is None:
        terms["bij"] = bijectivity(C_xy, C_yx)
        terms["orth"] = orthogonality(C_xy, C_yx)
    else:
        D = torch.diag(partial_y)
        terms["bij"] = frob2(D @ (C_yx @ C_xy) @ D - D)
        terms["orth"] = frob2(C_xy.T @ C_xy - D)
    terms["couple"] = coupling(C_xy, C_yx, Cpi_xy, Cpi_yx)
    terms["contrast"] = contrastive(Cpi_xx, Cpi_yy)
    if w.get("dirichlet", 0) and ops_x is not None and ops_y is not None:
        terms["dirichlet"] = dirichlet(soft_map(F_y, fx, tau, smp_x.bias), ops_x.xyz[smp_x.idx], ops_y.stiffness)
    total = sum(w[name] * val for name, val in terms.items())
    return total, terms


def dense_pair_loss(F_x, F_y, C_xy, C_yx, ops_x, ops_y, weights=None, tau=TAU):
    """The straightforward loss: full n x n soft maps (reference for tests and benchmarks)."""
    w = dict(DEFAULT_WEIGHTS, **(weights or {}))
    terms = {
        "bij": bijectivity(C_xy, C_yx),
        "orth": orthogonality(C_xy, C_yx),
        "couple": coupling(C_xy, C_yx, ops_y.evecs_trans @ soft_map(F_y, F_x, tau) @ ops_x.evecs,
                           ops_x.evecs_trans @ soft_map(F_x, F_y, tau) @ ops_y.evecs),
        "contrast": contrastive(ops_x.evecs_trans @ soft_map(F_x, F_x, tau) @ ops_x.evecs,
                                ops_y.evecs_trans @ soft_map(F_y, F_y, tau) @ ops_y.evecs),
    }
    return sum(w[n] * v for n, v in terms.items()), terms
