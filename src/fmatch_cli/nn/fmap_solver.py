"""Self-adaptive regularised functional map solver (the paper's section 3.1).

C_xy = argmin_C ||C A_x - A_y||^2 + lambda * sum_ij [M_res^gamma]_ij C_ij^2, with
A_x = Phi_x^+ F_x (k, c). Row i of C_xy solves the k x k system
(A_x A_x^T + lambda diag(M[i, :])) C_i = A_x A_y[i, :]^T; all rows in one batched call.
lambda > 0 and gamma in (0, 1) are learned (log-lambda, sigmoid-gamma).
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn


def safe_pow(x: torch.Tensor, gamma: torch.Tensor) -> torch.Tensor:
    """x ** gamma for x >= 0 with a finite gradient in gamma at x == 0 (where it is 0)."""
    pos = x > 0
    safe = torch.where(pos, x, torch.ones_like(x))
    return torch.where(pos, torch.exp(gamma * torch.log(safe)), torch.zeros_like(x))


def resolvent_mask(evals_x: torch.Tensor, evals_y: torch.Tensor, gamma: torch.Tensor) -> torch.Tensor:
    """M_res (k_y, k_x): [i, j] penalises C_ij between eigenvalue i of Y and j of X (Ren et al. 2019)."""
    scale = torch.maximum(evals_x.max(), evals_y.max()).clamp(min=1e-12)
    ax = safe_pow(evals_x / scale, gamma)
    ay = safe_pow(evals_y / scale, gamma)
    re = (ay / (ay ** 2 + 1))[:, None] - (ax / (ax ** 2 + 1))[None, :]
    im = (1 / (ay ** 2 + 1))[:, None] - (1 / (ax ** 2 + 1))[None, :]
    return re ** 2 + im ** 2


def _lapack(dtype, name: str):
    """scipy's LAPACK routine `name` ('potrf', 'potrs') for float32 or float64 arrays."""
    from scipy.linalg import lapack

    return getattr(lapack, ("s" if dtype in (torch.float32, np.float32) else "d") + name)


def _cpu_row_factor(S: torch.Tensor, D: torch.Tensor, lam: float):
    """Cholesky factors (k, k, k) of the k systems S + lam diag(D[i]), one by one with LAPACK,
    or None when one is not positive definite.

    Each system is formed in a (k, k) slot that potrf overwrites with its factor, so the
    (k, k, k) batch is written once; torch's batched Cholesky makes several extra (k, k, k)
    copies (diag_embed, add, clone, tril), which at k = 200 cost more than the factorisations
    themselves on a memory-bound CPU."""
    potrf = _lapack(S.dtype, "potrf")
    S_np = S.detach().numpy()
    lamD = (lam * D.detach()).numpy()
    k = S_np.shape[0]
    fac = np.empty((D.shape[0], k, k), dtype=S_np.dtype)
    for i in range(D.shape[0]):
        K = fac[i]
        K[...] = S_np
        K.flat[::k + 1] += lamD[i]
        # K.T is the Fortran-ordered view of the same symmetric matrix: factored in place
        if potrf(K.T, lower=1, clean=0, overwrite_a=1)[1] != 0:
            return None
    return fac


def _cpu_row_solve(fac: np.ndarray, B: torch.Tensor) -> torch.Tensor:
    """Rows X[i] = K_i^-1 B[i] from the factors of _cpu_row_factor."""
    potrs = _lapack(fac.dtype, "potrs")
    B_np = B.detach().contiguous().numpy()
    X = np.empty(B_np.shape, dtype=fac.dtype)
    for i in range(B_np.shape[0]):
        X[i] = potrs(fac[i].T, B_np[i], lower=1)[0]
    return torch.from_numpy(X)


class _RowSolve(torch.autograd.Function):
    """X[i] = (S + lam * diag(D[i]))^-1 B[i] for all rows i, S (k, k) SPD-ish, D, B (k, k).

    The backward pass reuses the forward factorisation: with U[i] = K_i^-1 G[i],
    dB = U, dS = -U^T X, dD = -lam * U * X, dlam = -sum(U * X * D). This avoids
    autograd's dense (k, k, k) gradient of the batched factorisation. On the CPU the rows
    are factored one by one with LAPACK (see _cpu_row_factor); elsewhere, or when a system
    is not positive definite, batched torch calls (LU for the latter).
    """

    @staticmethod
    def forward(ctx, S, D, B, lam):
        ctx.mode = None
        if S.device.type == "cpu" and S.dtype in (torch.float32, torch.float64):
            fac = _cpu_row_factor(S, D, float(lam.detach()))
            if fac is not None:
                X = _cpu_row_solve(fac, B)
                ctx.mode, ctx.fac = "cpu", fac
                ctx.save_for_backward(X, D, lam)
                return X
        systems = S.unsqueeze(0) + lam * torch.diag_embed(D)          # (k, k, k)
        L, info = torch.linalg.cholesky_ex(systems)
        if bool((info > 0).any()):  # not positive definite: LU for every row
            LU, piv = torch.linalg.lu_factor(systems)
            X = torch.linalg.lu_solve(LU, piv, B.unsqueeze(-1)).squeeze(-1)
            ctx.save_for_backward(X, D, lam, LU, piv)
            ctx.mode = "lu"
        else:
            X = torch.cholesky_solve(B.unsqueeze(-1), L).squeeze(-1)
            ctx.save_for_backward(X, D, lam, L)
            ctx.mode = "cholesky"
        return X

    @staticmethod
    def backward(ctx, G):
        X, D, lam, *fac = ctx.saved_tensors
        if ctx.mode == "cpu":
            U = _cpu_row_solve(ctx.fac, G).to(G.dtype)
        elif ctx.mode == "lu":
            LU, piv = fac
            U = torch.linalg.lu_solve(LU, piv, G.unsqueeze(-1), adjoint=True).squeeze(-1)
        else:
            U = torch.cholesky_solve(G.unsqueeze(-1), fac[0]).squeeze(-1)
        UX = U * X
        return -U.T @ X, -lam * UX, U, -(UX * D).sum()


class RegularizedFMSolver(nn.Module):
    """forward(A_x, A_y, evals_x, evals_y) -> C_xy (k_y, k_x), mapping X coefficients to Y."""

    def __init__(self, lambda_init: float = 100.0, gamma_init: float = 0.5):
        super().__init__()
        g = min(max(gamma_init, 1e-4), 1 - 1e-4)
        self.log_lambda = nn.Parameter(torch.tensor(math.log(lambda_init)))
        self.gamma_logit = nn.Parameter(torch.tensor(math.log(g / (1 - g))))

    @property
    def lam(self) -> torch.Tensor:
        return self.log_lambda.exp()

    @property
    def gamma(self) -> torch.Tensor:
        return torch.sigmoid(self.gamma_logit)

    def forward(self, A_x, A_y, evals_x, evals_y, lam: torch.Tensor | None = None):
        lam = self.lam if lam is None else lam
        mask = resolvent_mask(evals_x, evals_y, self.gamma)            # (k, k)
        AAt = A_x @ A_x.T                                              # (k, k)
        rhs = A_y @ A_x.T                                              # (k, k): row i is (A_x A_y[i]^T)^T
        return _RowSolve.apply(AAt, mask, rhs, lam)                    # (k_y, k_x)

    def reference(self, A_x, A_y, evals_x, evals_y):
        """The same solve through plain autograd, for tests and the reference benchmark."""
        mask = resolvent_mask(evals_x, evals_y, self.gamma)
        systems = (A_x @ A_x.T).unsqueeze(0) + self.lam * torch.diag_embed(mask)
        return torch.linalg.solve(systems, (A_y @ A_x.T).unsqueeze(-1)).squeeze(-1)
