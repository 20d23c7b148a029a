"""Canonical pose for coordinate-input models: each shape in its own principal-axis frame.

A model trained with ``--input xyz --pose canonical`` never sees a file's axes. Each shape's
unit-area coordinates are expressed in the frame of its area-weighted principal axes,
``c = xyz @ R`` with R = [e_0, e_1, e_0 x e_1] (columns): the largest axis e_0 (for a
four-legged animal, head to tail) becomes x, the second e_1 (up) becomes y. The frame is
rotation-equivariant; only the signs of e_0 and e_1 are undetermined, so each shape has four
candidate frames (all proper rotations). Training takes, for each training shape, the
candidate nearest its file's own frame (training data is upright with +y up) and turns it
by any angle about up, so the sign of e_0 (which end is the head) is no cue; matching takes,
for each pair, the signs of e_1 (up) of A and B whose pair loss (model_choice) is lowest.
"""
from __future__ import annotations

import copy
import itertools

import torch

SIGNS = ((1.0, 1.0), (-1.0, 1.0), (1.0, -1.0), (-1.0, -1.0))  # (e_0, e_1) of the four frames
# what matching tries: flipping e_0 (and so e_2) is a half turn about up, which training covers
CANDIDATES = ((1.0, 1.0), (1.0, -1.0))


def principal_axes(xyz: torch.Tensor, mass: torch.Tensor) -> torch.Tensor:
    """(3, 3) float64, columns the area-weighted principal axes of the (n, 3) points with vertex
    weights mass (n,), the largest variance first (signs as eigh gives them)."""
    w = (mass / mass.sum()).double()
    x = xyz.double()
    x = x - (w[:, None] * x).sum(0)
    _, vecs = torch.linalg.eigh((w[:, None] * x).T @ x)  # ascending eigenvalues
    return vecs.flip(1)


def principal_frames(xyz: torch.Tensor, mass: torch.Tensor, signs=SIGNS) -> torch.Tensor:
    """(len(signs), 3, 3) proper rotations R (columns e_0, e_1, e_2): the principal-axis frames
    of the (n, 3) points with vertex weights mass (n,), one per sign choice of e_0, e_1."""
    axes = principal_axes(xyz, mass)
    e0, e1 = axes[:, 0], axes[:, 1]
    frames = []
    for s0, s1 in signs:
        a, b = s0 * e0, s1 * e1
        frames.append(torch.stack([a, b, torch.linalg.cross(a, b)], dim=1))
    return torch.stack(frames).to(xyz.dtype)


def axis_frames(xyz: torch.Tensor, mass: torch.Tensor, ups=range(6)) -> torch.Tensor:
    """(len(ups), 3, 3) proper rotations whose second column (up) is one of the six signed
    principal axes (up index u: axis u // 2, sign + for even u) and whose first is the next
    principal axis: for a partial shape, whose principal axes need not keep the full shape's
    order, every axis is a candidate for up in training (training_frame); a turn about up,
    which training covers, gives the other frames with that up."""
    axes = principal_axes(xyz, mass)
    frames = []
    for u in ups:
        b = axes[:, u // 2] * (1.0 if u % 2 == 0 else -1.0)
        a = axes[:, (u // 2 + 1) % 3]
        frames.append(torch.stack([a, b, torch.linalg.cross(a, b)], dim=1))
    return torch.stack(frames).to(xyz.dtype)


def training_frame(xyz: torch.Tensor, mass: torch.Tensor, any_up: bool = False) -> torch.Tensor:
    """(3, 3) the principal frame nearest the identity (largest trace): the candidate that
    keeps an upright training shape upright. any_up: among the frames with any principal
    axis up (axis_frames, and their half turns about up), as for a partial shape."""
    if any_up:
        frames = axis_frames(xyz, mass)
        half = torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=frames.dtype))
        frames = torch.cat([frames, frames @ half])
    else:
        frames = principal_frames(xyz, mass)
    return frames[int(torch.argmax(frames.diagonal(dim1=1, dim2=2).sum(1)))]


def posed(ops, R: torch.Tensor):
    """A view of ShapeOps `ops` whose coordinates are ops.xyz @ R (the other operators shared)."""
    out = copy.copy(ops)  # shallow: the spectral tensors are shared, not copied
    out.xyz = (ops.xyz @ R.to(ops.xyz)).contiguous()
    return out


def uses_pose(model) -> bool:
    """Whether the model's input is coordinates in the canonical pose."""
    return model.config.get("input_type") == "xyz" and model.config.get("rotation") == "canonical"


def up_name(u: int) -> str:
    """The up of axis_frames' frame u as text: '+e1' is the second principal axis, as it points."""
    return ("+" if u % 2 == 0 else "-") + f"e{u // 2}"


@torch.no_grad()
def best_pose(model, ops_a, ops_b, loss_fn, any_up_a: bool = False, with_features: bool = False) -> tuple:
    """(ops_a', ops_b', loss, (i, j)): A and B in the candidate frames i, j (CANDIDATES: up
    either way) whose loss_fn(model, F_a, F_b, ops_a', ops_b') is lowest; 2 + 2 feature
    passes, 4 losses. any_up_a (a partial A, whose principal axes need not keep the full
    shape's order): A's candidates are axis_frames, any principal axis up (i indexes them);
    6 + 2 feature passes, 12 losses. with_features: also (F_a, F_b) of those frames."""
    frames_a = axis_frames(ops_a.xyz, ops_a.mass) if any_up_a else principal_frames(ops_a.xyz, ops_a.mass, CANDIDATES)
    cand_a = [posed(ops_a, R) for R in frames_a]
    cand_b = [posed(ops_b, R) for R in principal_frames(ops_b.xyz, ops_b.mass, CANDIDATES)]
    F_a = [model.features(o) for o in cand_a]
    F_b = [model.features(o) for o in cand_b]
    best = None
    for i, j in itertools.product(range(len(cand_a)), range(len(cand_b))):
        loss = float(loss_fn(model, F_a[i], F_b[j], cand_a[i], cand_b[j]))
        if best is None or loss < best[0]:
            best = (loss, i, j)
    loss, i, j = best
    if with_features:
        return cand_a[i], cand_b[j], loss, (i, j), (F_a[i], F_b[j])
    return cand_a[i], cand_b[j], loss, (i, j)
