"""Deformation refinement: A's points moved onto B along a map, smoothly, so that coordinates
can weigh more in the map's next search (a non-rigid ICP in A's spectral basis).

A map p2p_ab sends each vertex of A to a point of B; the displacement Y_a - X_a (n_a, 3) it
implies is noisy where the map is wrong. Low-passed to A's first m eigenfunctions it is a
smooth deformation that brings A into B's pose without following single wrong vertices; with
A so deformed, the coordinates of corresponding points nearly agree, and a search that weighs
them heavily sharpens the map where the features alone are vague. Each stage of a schedule
takes more eigenfunctions (a finer deformation) and a higher coordinate weight.
"""
from __future__ import annotations

import torch


def smooth_displacement(X_a: torch.Tensor, Y_a: torch.Tensor, evecs_a: torch.Tensor,
                        evecs_trans_a: torch.Tensor, m: int) -> torch.Tensor:
    """(n_a, 3) points X_a moved towards their targets Y_a (n_a, 3) by the displacement Y_a - X_a
    projected on the first m eigenfunctions of A: X_a + Phi_m Phi_m^+ (Y_a - X_a), with
    evecs_a (n_a, k) Phi and evecs_trans_a (k, n_a) Phi^+ (mass-weighted transpose)."""
    m = min(int(m), evecs_a.shape[1])
    D = Y_a - X_a
    return X_a + evecs_a[:, :m] @ (evecs_trans_a[:m] @ D)
