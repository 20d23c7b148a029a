"""DiffusionNet feature extractor (Sharp et al., TOG 2022), written from the paper.

Shapes: n vertices, K = k_eig eigenpairs used for diffusion, C = width.
Operators come from one `SpectralShape` through `ShapeOps` (torch tensors).
"""
from __future__ import annotations

import contextlib
import copy
import math
import warnings
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


def sparse_to_torch(m, device=None) -> torch.Tensor:
    """scipy CSR (n, n) -> torch sparse CSR float32."""
    m = m.tocsr()
    with warnings.catch_warnings():  # "sparse CSR support is in beta"
        warnings.simplefilter("ignore")
        return torch.sparse_csr_tensor(torch.from_numpy(m.indptr.astype(np.int64)),
                                       torch.from_numpy(m.indices.astype(np.int64)),
                                       torch.from_numpy(m.data.astype(np.float32)),
                                       size=m.shape, device=device)


@dataclass
class ShapeOps:
    """Torch views of the per-shape operators the network, solver and losses use.

    mass (n,), evals (k,), evecs (n, k), evecs_trans (k, n), grad_x / grad_y (n, n)
    sparse, wks (n, 128), xyz (n, 3) unit-area coordinates, stiffness (n, n) sparse,
    leverage (n,) = m_i |Phi_i|^2, the sampled losses' draw weights (computed once here).
    """

    mass: torch.Tensor
    evals: torch.Tensor
    evecs: torch.Tensor
    evecs_trans: torch.Tensor
    grad_x: torch.Tensor
    grad_y: torch.Tensor
    wks: torch.Tensor
    xyz: torch.Tensor
    stiffness: torch.Tensor | None = None          # (n, n) sparse W, for the Dirichlet term
    k_diff: int = 128
    evecs_diff: torch.Tensor | None = None        # (n, k_diff) contiguous, for diffusion
    evecs_trans_diff: torch.Tensor | None = None  # (k_diff, n)
    leverage: torch.Tensor | None = None

    def __post_init__(self):
        kd = min(self.k_diff, self.evecs.shape[1])
        self.evecs_diff = self.evecs[:, :kd].contiguous()
        self.evecs_trans_diff = self.evecs_trans[:kd].contiguous()
        if self.leverage is None:
            self.leverage = self.mass * (self.evecs * self.evecs).sum(1)

    @property
    def n(self) -> int:
        return int(self.mass.shape[0])

    def at_area(self, area: float) -> "ShapeOps":
        """A view of the shape scaled from unit area to total area `area` (lengths by sqrt(area)):
        coordinates, eigenvalues (1 / area) and gradients (1 / sqrt(area)) change; mass, the
        eigenfunctions and the stiffness are kept, so functional maps keep their normalisation.
        A partial shape at its full shape's scale has the spectrum and coordinates of that part
        of the full shape, which unit area would blow up by 1 / sqrt(area) in length."""
        if area == 1.0:
            return self
        out = copy.copy(self)  # shallow: the unchanged tensors are shared
        s = math.sqrt(area)
        out.xyz, out.evals = self.xyz * s, self.evals / area
        out.grad_x, out.grad_y = self.grad_x * (1.0 / s), self.grad_y * (1.0 / s)
        return out

    @classmethod
    def from_shape(cls, s, device=None) -> "ShapeOps":
        t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32, device=device)
        evecs = t(s.evecs)
        mass = t(s.mass)
        return cls(mass=mass, evals=t(s.evals), evecs=evecs,
                   evecs_trans=(evecs * mass[:, None]).T.contiguous(),
                   grad_x=sparse_to_torch(s.grad_x, device), grad_y=sparse_to_torch(s.grad_y, device),
                   wks=t(s.wks), xyz=t(s.vertices), stiffness=sparse_to_torch(s.stiffness, device))


def float32_region(x: torch.Tensor):
    """A block where autocast (training with --bf16) is off; nothing when it is not on."""
    dev = x.device.type
    return torch.autocast(dev, enabled=False) if torch.is_autocast_enabled(dev) else contextlib.nullcontext()


class LearnedTimeDiffusion(nn.Module):
    """Per-channel heat diffusion in the spectral basis: x -> Phi exp(-Lambda t) Phi^T M x."""

    def __init__(self, width: int):
        super().__init__()
        self.diffusion_time = nn.Parameter(torch.zeros(width))

    def forward(self, x, evals, evecs, evecs_trans):
        # x (n, C); evals (K,); evecs (n, K); evecs_trans (K, n)
        with torch.no_grad():
            self.diffusion_time.clamp_(min=1e-8)
        spec = evecs_trans @ x                                         # (K, C)
        coefs = torch.exp(-evals[:, None] * self.diffusion_time[None, :])
        return evecs @ (coefs * spec)                                  # (n, C)


class SpatialGradientFeatures(nn.Module):
    """tanh(<g, A g>) for per-vertex tangent gradient vectors g = (gx, gy), A complex-linear."""

    def __init__(self, width: int):
        super().__init__()
        self.A_re = nn.Linear(width, width, bias=False)
        self.A_im = nn.Linear(width, width, bias=False)

    def forward(self, gx, gy):
        b_re = self.A_re(gx) - self.A_im(gy)
        b_im = self.A_re(gy) + self.A_im(gx)
        return torch.tanh(gx * b_re + gy * b_im)


class DiffusionNetBlock(nn.Module):
    def __init__(self, width: int, mlp_hidden: int | None = None):
        super().__init__()
        h = mlp_hidden or width
        self.diffusion = LearnedTimeDiffusion(width)
        self.gradient_features = SpatialGradientFeatures(width)
        self.mlp = nn.Sequential(nn.Linear(3 * width, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(),
                                 nn.Linear(h, width))

    def forward(self, x, ops: ShapeOps, k_eig: int):
        if ops.evecs_diff.shape[1] == k_eig:
            evecs, evecs_trans = ops.evecs_diff, ops.evecs_trans_diff
        else:
            evecs, evecs_trans = ops.evecs[:, :k_eig], ops.evecs_trans[:k_eig]
        with float32_region(x):  # spectral diffusion and sparse gradients: float32 under autocast
            x = x.float()
            x_diff = self.diffusion(x, ops.evals[:k_eig], evecs, evecs_trans)
            gx = ops.grad_x @ x_diff
            gy = ops.grad_y @ x_diff
        x_grad = self.gradient_features(gx, gy)
        return x + self.mlp(torch.cat([x, x_diff, x_grad], dim=1))


class DiffusionNet(nn.Module):
    """Features (n, c_out) from WKS or xyz input. They are not normalised here: the solver
    takes them as they are, and soft maps L2-normalise them per vertex first."""

    def __init__(self, c_in: int = 128, c_out: int = 256, width: int = 128, n_blocks: int = 4,
                 k_eig: int = 128, input_type: str = "wks", rotation: str = "so3"):
        super().__init__()
        if rotation not in ROTATIONS:
            raise ValueError(f"rotation must be one of {ROTATIONS}, not {rotation!r}")
        self.config = dict(c_in=c_in, c_out=c_out, width=width, n_blocks=n_blocks, k_eig=k_eig,
                           input_type=input_type, rotation=rotation)
        self.k_eig = k_eig
        self.input_type = input_type
        self.rotation = rotation
        self.first = nn.Linear(c_in, width)
        self.blocks = nn.ModuleList(DiffusionNetBlock(width) for _ in range(n_blocks))
        self.last = nn.Linear(width, c_out)

    def input_features(self, ops: ShapeOps, augment: bool = False) -> torch.Tensor:
        if self.input_type == "wks":
            return ops.wks
        xyz = ops.xyz
        if augment:
            xyz = random_rotate_scale(xyz) if self.rotation == "so3" else random_pose_jitter(xyz)
        return xyz

    def forward(self, ops: ShapeOps, augment: bool = False) -> torch.Tensor:
        return self.head(self.trunk(ops, len(self.blocks), augment), ops, len(self.blocks))

    def trunk(self, ops: ShapeOps, n_blocks: int, augment: bool = False) -> torch.Tensor:
        """Hidden features (n, width) after the input layer and the first n_blocks blocks."""
        x = self.first(self.input_features(ops, augment))
        for block in self.blocks[:n_blocks]:
            x = block(x, ops, self.k_eig)
        return x

    def head(self, x: torch.Tensor, ops: ShapeOps, start: int) -> torch.Tensor:
        """Output features (n, c_out) from the hidden features after block `start`."""
        for block in self.blocks[start:]:
            x = block(x, ops, self.k_eig)
        return self.last(x)


ROTATIONS = ("so3", "canonical")  # xyz input: any rotation, or the canonical pose (pose.py)


def _axis_rotation(axis: int, t: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(t), torch.sin(t)
    R = torch.eye(3, device=t.device, dtype=t.dtype)
    i, j = [a for a in range(3) if a != axis]
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def random_pose_jitter(xyz: torch.Tensor, turn: float = math.pi, tilt: float = math.radians(10),
                       scale_range=(0.9, 1.1), noise_std: float = 0.01, noise_clip: float = 0.05) -> torch.Tensor:
    """(n, 3) points of a shape in its canonical pose, turned about the up axis (y) by up to
    `turn` and tilted about x and z by up to `tilt` (uniform angles, radians), scaled per
    axis by factors in scale_range, plus Gaussian noise (std noise_std, clipped at noise_clip).
    Any turn by default: the principal axes fix up but not which end is the head (the
    animals of SMAL_r face either way along it), so the heading must not be a cue; the tilt is
    what the principal-axis frame of another pose or another animal may differ by."""
    dev = xyz.device
    angle = lambda m: (torch.rand((), device=dev) * 2 - 1) * m
    R = _axis_rotation(1, angle(turn)) @ _axis_rotation(0, angle(tilt)) @ _axis_rotation(2, angle(tilt))
    scale = torch.empty(3, device=dev).uniform_(*scale_range)
    noise = (torch.randn_like(xyz) * noise_std).clamp_(-noise_clip, noise_clip)
    return (xyz @ R.T) * scale + noise


def random_rotate_scale(xyz: torch.Tensor, scale_range=(0.9, 1.1)) -> torch.Tensor:
    """A random rotation (uniform on SO(3)) and isotropic scaling of (n, 3) points."""
    q = torch.randn(4, device=xyz.device)
    q = q / q.norm()
    w, x, y, z = q
    R = torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)]),
        torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)]),
        torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]),
    ])
    s = torch.empty(1, device=xyz.device).uniform_(*scale_range)
    return (xyz @ R.T) * s
