"""deform: the smooth displacement along a map, and the deformation refinement of network_p2p."""
import os

import numpy as np
import torch

from fmatch_cli.geometry.deform import smooth_displacement
from fmatch_cli.nn.diffusion_net import ShapeOps
from fmatch_cli.spectral.preprocess import load_shape

from conftest import icosphere, write_mesh

torch.set_num_threads(1)


def _ops(tmp_path, name, vertices, faces, k=40):
    path = os.path.join(str(tmp_path), name + ".off")
    write_mesh(path, vertices, faces)
    _, shape, _ = load_shape(path, k)
    return ShapeOps.from_shape(shape), shape


def _ellipsoid(subdivisions=3):
    v, f = icosphere(subdivisions)
    return v * np.array([2.0, 1.0, 0.6]), f


def test_smooth_displacement_keeps_smooth_motions_and_ignores_single_wrong_targets(tmp_path):
    v, f = _ellipsoid()
    ops, _ = _ops(tmp_path, "e", v, f)
    X = ops.xyz
    shift = torch.tensor([0.3, -0.1, 0.2], dtype=X.dtype)
    # a translation lies in the constant eigenfunction: reproduced with m = 1
    assert torch.allclose(smooth_displacement(X, X + shift, ops.evecs, ops.evecs_trans, 1), X + shift, atol=1e-4)
    # a displacement spanned by the first 10 eigenfunctions is reproduced with m = 10
    D = ops.evecs[:, :10] @ torch.randn(10, 3, generator=torch.Generator().manual_seed(0), dtype=X.dtype) * 0.05
    assert torch.allclose(smooth_displacement(X, X + D, ops.evecs, ops.evecs_trans, 10), X + D, atol=1e-4)
    # one wrong target, far away: the others barely move, and it moves only a fraction of the way
    Y = X.clone()
    Y[0] += torch.tensor([5.0, 0.0, 0.0], dtype=X.dtype)
    moved = smooth_displacement(X, Y, ops.evecs, ops.evecs_trans, 20)
    assert float((moved - X)[1:].norm(dim=1).max()) < 0.5
    assert float((moved - X)[0].norm()) < 1.0
    # m beyond k is all k
    assert torch.equal(smooth_displacement(X, Y, ops.evecs, ops.evecs_trans, 10 ** 6),
                       smooth_displacement(X, Y, ops.evecs, ops.evecs_trans, ops.evecs.shape[1]))


def test_deformation_refinement_sharpens_a_vague_map_of_a_bent_shape(tmp_path):
    """B an ellipsoid, A the same mesh bent (y += 0.4 x^2); features that tell only coarse
    position, plus noise: the feature-joined refinement leaves a blurred map; moving A onto B
    along it and searching with the coordinates weighing more sharpens it. Off for a model
    without the coordinate prior (coord_weight 0)."""
    from fmatch_cli.evaluate import geodesic_errors
    from fmatch_cli.matching.network_map import network_p2p

    v, f = _ellipsoid()
    bent = v.copy()
    bent[:, 1] += 0.4 * v[:, 0] ** 2
    ops_b, shape_b = _ops(tmp_path, "b", v, f)
    ops_a, _ = _ops(tmp_path, "a", bent, f)
    ident = np.arange(ops_b.n)
    err = lambda p: geodesic_errors(shape_b.vertices, shape_b.faces, p.numpy(), ident, ident).mean() * 100  # noqa: E731
    g = torch.Generator().manual_seed(0)
    W = torch.randn(3, 8, generator=g, dtype=ops_b.xyz.dtype)
    coarse = torch.tanh(1.5 * ops_b.xyz @ W)  # (n, 8) of B's rest coordinates, the same vertex order in A
    F_a = coarse + 0.15 * torch.randn(coarse.shape, generator=g, dtype=coarse.dtype)
    F_b = coarse + 0.15 * torch.randn(coarse.shape, generator=g, dtype=coarse.dtype)
    opts = dict(faces_a=f, refine=10, step=10, coord_weight=1.0)
    with torch.no_grad():
        before = network_p2p(F_a, F_b, ops_a, ops_b, f, **opts)[0]
        after = network_p2p(F_a, F_b, ops_a, ops_b, f, deform=((10, 16.0), (30, 64.0)), **opts)[0]
        no_prior = network_p2p(F_a, F_b, ops_a, ops_b, f, deform=((10, 16.0),), **dict(opts, coord_weight=0.0))[0]
        plain = network_p2p(F_a, F_b, ops_a, ops_b, f, **dict(opts, coord_weight=0.0))[0]
    assert err(after) < 0.7 * err(before), (err(after), err(before))
    assert torch.equal(no_prior, plain)
