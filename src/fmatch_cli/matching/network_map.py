"""The network map: feature nearest neighbours, then ZoomOut refinement in the spectral embedding
joined by the features (and, for canonical-pose models, the coordinates), then the deformation
refinement.

Direction: p2p_ab (n_a,) gives for each vertex of A a vertex of B; C_ba (k, k) takes
coefficients on B to A. All maps here index cleaned vertices (mesh.to_cleaned).
"""
from __future__ import annotations

import dataclasses

import torch

from ..fmaps.maps import (
    feature_embedding,
    feature_p2p,
    joint_span,
    nn_query_both,
    p2p_to_fmap,
    search,
    searches_subset,
    target_subset,
    zoomout,
    zoomout_both,
)
from ..geometry.deform import smooth_displacement
from ..geometry.pose import uses_pose
from ..nn.diffusion_net import ShapeOps
from ..settings import DEFAULTS


def _feature_map(F_a, F_b, faces_b, max_targets: int):
    """p2p_ab by feature similarity, over a fixed random subset of a B larger than max_targets."""
    targets = target_subset(F_b.shape[0], faces_b, max_targets)
    if targets is None:
        return feature_p2p(F_a, F_b)
    return targets.to(F_b.device)[feature_p2p(F_a, F_b[targets])]


def _feature_maps(F_a, F_b, faces_a, faces_b, max_targets: int):
    """(p2p_ab, p2p_ba) by feature similarity; one pass over the similarities unless a shape is
    larger than max_targets."""
    if not (searches_subset(F_a.shape[0], faces_a, max_targets) or searches_subset(F_b.shape[0], faces_b, max_targets)):
        normalize = torch.nn.functional.normalize
        return nn_query_both(*joint_span(normalize(F_a, dim=-1), normalize(F_b, dim=-1)))  # cosine as distance
    return _feature_map(F_a, F_b, faces_b, max_targets), _feature_map(F_b, F_a, faces_a, max_targets)


def heading_aligned(xyz_a, xyz_b, mass_a, p2p_ab, spread: float = 0.25, shift: bool = False):
    """(n_a, 3) A's canonical-pose coordinates (pose.py) turned to B's heading: as they are, or
    after a half turn about up (x, z negated), whichever puts more of A's area near the points
    of B the map p2p_ab sends it to (a Gaussian count, width `spread` times B's RMS radius, so
    that the parts the map has wrong do not decide). The frames leave which end is the head
    open, and the features are trained not to tell; the map, right over most of the body, does.
    shift: each candidate is also moved so that its centroid is that of the points the map
    sends it to (a part's frame is centred on the part, not on its place in B)."""
    X_b = xyz_b[p2p_ab]
    c_b = xyz_b.mean(0)
    width2 = 2 * (spread ** 2) * ((xyz_b - c_b) ** 2).sum(1).mean()
    best = None
    for signs in ((1.0, 1.0, 1.0), (-1.0, 1.0, -1.0)):  # as it is; a half turn about up (the other e_0 sign)
        X = xyz_a * torch.tensor(signs, dtype=xyz_a.dtype, device=xyz_a.device)
        if shift:
            X = X + (mass_a[:, None] * (X_b - X)).sum(0) / mass_a.sum()
        near = float((mass_a * torch.exp(-((X - X_b) ** 2).sum(1) / width2)).sum())
        if best is None or near > best[0]:
            best = (near, X)
    return best[1]


def coord_weight_for(model, weight: float = DEFAULTS.pose.coord_weight) -> float:
    """The coordinate prior's weight a model's maps use: `weight` for a canonical-pose model
    (pose.uses_pose), 0 for any other (its inputs have no frame)."""
    return weight if uses_pose(model) else 0.0


def network_p2p(F_a, F_b, ops_a: ShapeOps, ops_b: ShapeOps, faces_b=None, max_targets: int = DEFAULTS.refine.max_targets,
                refine: int = DEFAULTS.refine.start, feature_weight: float = DEFAULTS.refine.feature_weight,
                bijective: bool = True, faces_a=None, sinkhorn: bool = True, step: int = DEFAULTS.refine.step,
                axes: int = DEFAULTS.refine.feature_axes, coord_weight: float = 0.0, coord_shift: bool = False,
                deform=(), aligned: bool = False,
                transport_eps: float = DEFAULTS.refine.transport_eps, transport_iters: int = DEFAULTS.refine.transport_iters,
                stage_transport: bool = DEFAULTS.pose.stage_transport):
    """(p2p_ab, C_ba (k, k), p2p_ba or None) from network features (cleaned vertices).

    Each vertex of A goes to the vertex of B with the most similar feature (cosine); ZoomOut
    then refines the map from its first `refine` eigenfunctions to all k, `step` more in each
    iteration (refine 0: no refinement), each of its searches in the spectral embedding joined
    by the features' `axes` principal coordinates times feature_weight (0: plain ZoomOut).
    bijective: refine A -> B and B -> A together from one averaged functional map (maps.zoomout_both; p2p_ba is then returned),
    else A -> B alone (p2p_ba None); sinkhorn: the both-ways refinement reads its final maps
    from the entropic transport plan (maps.sinkhorn_maps). Chunked, no n x n matrix; on a shape larger than
    max_targets the searches into it start from a random subset and descend over its edges.

    coord_weight > 0 (canonical-pose shapes, pose.py): the shapes' coordinates, A turned to
    B's heading by the feature map (heading_aligned), join every search times coord_weight:
    a prior that keeps apart front and hind parts, which the features can confuse across body
    types. coord_shift (a partial A): A is also moved to where the feature map puts it
    (heading_aligned's shift).

    deform (with coord_weight > 0): stages (m, w) of the deformation refinement (deform.py):
    A's aligned coordinates moved along the map by its displacement low-passed to m
    eigenfunctions, then the refinement run again with coordinate weight w. aligned: A's
    coordinates are already in B's frame (no heading test). stage_transport: the transport plan
    (sinkhorn) ends the refinement before each stage too, not only the last."""
    maps = _network_maps(F_a, F_b, ops_a, ops_b, faces_b, max_targets, refine, feature_weight, bijective, faces_a,
                         sinkhorn, step, axes, coord_weight, coord_shift, aligned, transport_eps, transport_iters)
    if not deform or coord_weight <= 0:
        return maps[:3]
    X_a = maps[3]
    for n, (m, w) in enumerate(deform):  # each stage runs the whole refinement again (one iteration at all k
        # alone does worse)
        moved = dataclasses.replace(ops_a, xyz=smooth_displacement(X_a, ops_b.xyz[maps[0]], ops_a.evecs,
                                                                   ops_a.evecs_trans, m))
        maps = _network_maps(F_a, F_b, moved, ops_b, faces_b, max_targets, refine, feature_weight, bijective,
                             faces_a, sinkhorn and (stage_transport or n == len(deform) - 1), step, axes, w, False,
                             True, transport_eps, transport_iters)
    return maps[:3]


def _network_maps(F_a, F_b, ops_a, ops_b, faces_b, max_targets, refine, feature_weight, bijective, faces_a,
                  sinkhorn, step, axes, coord_weight, coord_shift, aligned, transport_eps, transport_iters):
    """network_p2p's maps, and A's coordinates as its searches used them (None without them)."""
    X_a = None
    emb_a, emb_b = (feature_embedding(F_a, F_b, dims=axes, weight=feature_weight) if refine and feature_weight > 0
                    else (None, None))
    if coord_weight > 0:
        X_b = ops_b.xyz
        X_a = ops_a.xyz if aligned else \
            heading_aligned(ops_a.xyz, X_b, ops_a.mass, _feature_map(F_a, F_b, faces_b, max_targets), shift=coord_shift)
        ca, cb = coord_weight * X_a, coord_weight * X_b
        unit = torch.nn.functional.normalize
        U_a, U_b = joint_span(unit(F_a, dim=-1), unit(F_b, dim=-1))
        P_a, P_b = torch.cat([U_a, ca], 1), torch.cat([U_b, cb], 1)  # (n, <= c + 3)
        emb_a, emb_b = (ca, cb) if emb_a is None else (torch.cat([emb_a, ca], 1), torch.cat([emb_b, cb], 1))

    def first():  # the first map A -> B
        if coord_weight > 0:
            return search(P_a, P_b, faces_b, max_targets)
        return _feature_map(F_a, F_b, faces_b, max_targets)

    def firsts():  # the first maps both ways
        if coord_weight <= 0:
            return _feature_maps(F_a, F_b, faces_a, faces_b, max_targets)
        if searches_subset(P_a.shape[0], faces_a, max_targets) or searches_subset(P_b.shape[0], faces_b, max_targets):
            return first(), search(P_b, P_a, faces_a, max_targets)
        return nn_query_both(P_a, P_b)

    if not refine:
        p2p_ab = first()
        return p2p_ab, p2p_to_fmap(p2p_ab, ops_a.evecs_trans, ops_b.evecs), None, X_a
    k = ops_a.evecs.shape[1]
    if not bijective:
        p2p_ab, k0 = first(), min(refine, k)
        C_ba = p2p_to_fmap(p2p_ab, ops_a.evecs_trans[:k0], ops_b.evecs[:, :k0])
        p2p_ab, C_ba = zoomout(C_ba, ops_a.evecs, ops_b.evecs, ops_a.evecs_trans, k, step=step,
                               faces_b=faces_b, max_targets=max_targets, emb_a=emb_a, emb_b=emb_b)
        return p2p_ab, C_ba, None, X_a
    p2p_ab, p2p_ba = firsts()
    p2p_ab, p2p_ba, C_ba = zoomout_both(p2p_ab, p2p_ba, ops_a.evecs, ops_b.evecs, ops_a.evecs_trans,
                                        ops_b.evecs_trans, refine, k, step=step, faces_a=faces_a,
                                        faces_b=faces_b, max_targets=max_targets, emb_a=emb_a, emb_b=emb_b,
                                        mass_a=ops_a.mass if sinkhorn else None,
                                        mass_b=ops_b.mass if sinkhorn else None,
                                        transport=(transport_eps, transport_iters))
    return p2p_ab, C_ba, p2p_ba, X_a
