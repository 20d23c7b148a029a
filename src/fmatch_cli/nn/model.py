"""The matcher: DiffusionNet features plus the self-adaptive functional map solver."""
from __future__ import annotations

import torch
from torch import nn

from .diffusion_net import DiffusionNet, ShapeOps
from .fmap_solver import RegularizedFMSolver


class FMatchModel(nn.Module):
    """features(ops) -> F (n, c);  fmaps(F_x, F_y, ops_x, ops_y) -> (C_xy, C_yx), each (k, k)."""

    def __init__(self, input_type: str = "wks", c_out: int = 256, width: int = 128, n_blocks: int = 4,
                 k_eig: int = 128, lambda_init: float = 100.0, gamma_init: float = 0.5,
                 rotation: str = "so3"):
        super().__init__()
        c_in = 128 if input_type == "wks" else 3
        self.config = dict(input_type=input_type, c_out=c_out, width=width, n_blocks=n_blocks,
                           k_eig=k_eig, lambda_init=lambda_init, gamma_init=gamma_init, rotation=rotation)
        self.net = DiffusionNet(c_in=c_in, c_out=c_out, width=width, n_blocks=n_blocks, k_eig=k_eig,
                                input_type=input_type, rotation=rotation)
        self.solver = RegularizedFMSolver(lambda_init, gamma_init)

    def features(self, ops: ShapeOps, augment: bool = False) -> torch.Tensor:
        return self.net(ops, augment=augment)

    def fmaps(self, F_x, F_y, ops_x: ShapeOps, ops_y: ShapeOps):
        return self.fmaps_from_coefs(ops_x.evecs_trans @ F_x, ops_y.evecs_trans @ F_y, ops_x, ops_y)

    def fmaps_from_coefs(self, A_x, A_y, ops_x: ShapeOps, ops_y: ShapeOps):
        """(C_xy, C_yx) from the features' spectral coefficients A = Phi^+ F, each (k, c)."""
        C_xy = self.solver(A_x, A_y, ops_x.evals, ops_y.evals)
        C_yx = self.solver(A_y, A_x, ops_y.evals, ops_x.evals)
        return C_xy, C_yx

    def learned(self) -> dict:
        return dict(lambda_=float(self.solver.lam.detach()), gamma=float(self.solver.gamma.detach()))
