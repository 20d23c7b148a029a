"""Inference: network features, test-time adaptation, point-map extraction, ZoomOut baseline,
and the batch runner.

Direction: `match(A, B)` returns p2p_ab, one vertex of B for each original vertex of A.
"""
from __future__ import annotations

import copy
import dataclasses
import os
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from . import axiomatic, confidence
from .anchors import SOURCES, SPREAD, anchored_map, distortion_of, edge_graph, placed_piece, spread_map
from .checkpoint import PARTIAL_MODELS, installed_models, load_model
from .coverage import coverage_mask, coverage_summary
from .deform import smooth_displacement
from .errors import FmatchError
from .losses import pair_loss, partial_diag, sample_shape
from .maps import (MAX_TARGETS, feature_embedding, feature_p2p, nn_query_both, p2p_to_fmap, search,
                   searches_subset, target_subset, to_original, zoomout, zoomout_both)
from .model_choice import AUTO, choose_model
from .pose import CANDIDATES, up_name, uses_pose
from .nn.diffusion_net import ShapeOps
from .preprocess import load_shape
from .rigid import map_starts, position_starts, register_part, turn_starts

DEFAULT_TTA = "auto"  # the adaptive rule (TTAPolicy, docs/tta.md); an integer is a fixed number of steps
DEFAULT_REFINE = 40  # ZoomOut after the feature map, from this many eigenfunctions
REFINE_STEP = 80  # its growth per iteration (40, 120, 200)
DEFAULT_FEATURE_WEIGHT = 6.0  # features' weight in the refinement's searches
DEFAULT_FEATURE_AXES = 32  # the features' principal axes joined to the spectral embedding
DEFAULT_COORD_WEIGHT = 1.0  # canonical-pose coordinates in the searches (coordinate-input models)
# the deformation refinement's stages (eigenfunctions of the displacement, coordinate weight), full
# pairs of a canonical-pose model (deform.py, docs/pose.md)
DEFAULT_DEFORM = ((30, 128.0), (100, 256.0))
PARTIAL_ANY_UP = False  # a partial A's frames: any principal axis up, or only the second (either way)
PARTIAL_DEFORM = False  # the deformation refinement for a partial A too (docs/pose.md: too little gain)
# a partial A rigidly registered onto B (rigid.py): trusted below this residual (B's vertex spacings),
# then its maps searched again with its moved coordinates weighing PARTIAL_RIGID_WEIGHT
PARTIAL_RIGID = 1.3
PARTIAL_RIGID_WEIGHT = 256.0
RIGID_ENOUGH = 0.5  # below this residual from the map's starts and the files' frame, no rotations are tried
RIGID_POSITIONS = 16  # above RIGID_ENOUGH after the rotations too: the cube's turns at this many places over B (0: not)
# where it does not place A: its largest piece placed (fit trimmed to ANCHORED_KEEP of A, scored by the
# ANCHORED_SHARE quantile) and the rest matched by geodesic distances to anchors on it (anchors.py), kept
# where that map's geodesic distortion is below ANCHORED_DISTORTION times the other map's and it turns
# over less than ANCHORED_ORIENTATION of A's area
PARTIAL_ANCHORED = True
ANCHORED_KEEP, ANCHORED_SHARE = 0.5, 0.4
ANCHORED_SPREAD = SPREAD  # a kept anchored map matched again from this many anchors over all of A (0: not)
# the piece's fit searched again from the cube's rotations at this many places over B (rigid.position_starts;
# 0: not), taken where it is tighter and its anchored map less distorted
ANCHORED_POSITIONS = 16
ANCHORED_ZOOM = (20, 100)  # the anchored map smoothed by one-way ZoomOut from 20 to 100 eigenfunctions
ANCHORED_DISTORTION = 0.5
ANCHORED_ORIENTATION = 0.25


@dataclass
class MatchResult:
    p2p_ab: np.ndarray                      # (n_a original,) vertices of B
    p2p_ba: np.ndarray | None = None        # (n_b original,) vertices of A, with --both
    C_ba: np.ndarray | None = None          # (k, k) functional map B -> A coefficients
    coverage_b: np.ndarray | None = None    # (n_b original,) bool, the part of B a partial A covers
    seconds: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)


def test_time_adapt(model, ops_a, ops_b, steps: int, sample: int = 1000, lr: float = 1e-3, seed: int = 0,
                    partial_a=None, scope: str = "last"):
    """(model, (F_a, F_b)): a copy of the model adapted to one pair by `steps` Adam steps of the
    unsupervised loss (gradient norm clipped to 1), and its features (n, c) of both shapes, made
    from the frozen hidden features that TTA computed anyway. partial_a: diagonal target (k,)
    when A is a partial shape.

    scope "all" adapts every weight; "head" adapts the last DiffusionNet block, the output
    layer and the solver's lambda and gamma, on hidden features of the first blocks computed
    once, which makes a step about four times cheaper; "last" adapts only the output layer
    and the solver, on the hidden features of all blocks computed once.
    """
    if steps <= 0:
        with torch.no_grad():
            return model, (model.features(ops_a), model.features(ops_b))
    tuned = copy.deepcopy(model).train()
    adapter = TTAStage(tuned, ops_a, ops_b, scope, sample, lr, torch.Generator().manual_seed(seed), partial_a)
    for _ in range(steps):
        adapter.step()
    return tuned.eval(), adapter.features()


@dataclass(frozen=True)
class TTAPolicy:
    """The adaptive TTA rule (docs/tta.md; thresholds chosen on validation pairs of training shapes).

    Two full shapes are first matched with the trained weights: a map at least `confident`
    (confidence.score) is kept without adaptation; after a less confident one far_scope adapts
    for doubtful_steps steps, and with `select` the adapted map is kept only where its geodesic
    distortion (map_distortions) is not above the trained weights' map's (a partial A's adapted
    map is always kept). None: no such test (and never for a partial A); then the rule below
    decides.

    The first loss (of the trained weights) says how far the pair is from what the model was
    trained on. Below far_loss near_scope adapts (by default the output layer and solver,
    scope "last"); above it far_scope (by default the last block too). Either way adaptation
    goes on while the loss falls: it stops when the mean loss of the last `window` steps is
    less than min_drop (relative) below the mean of the `window` steps before (loss_plateau),
    or at the scope's step budget."""

    window: int = 3
    min_drop: float = 0.02
    max_steps: int = 30          # budget with near_scope
    far_loss: float = 670.0      # first loss: in-domain validation pairs 56-595, out-of-domain 760-1310
    far_scope: str = "head"
    far_max_steps: int = 60      # budget with far_scope
    near_scope: str = "last"
    confident: float | None = confidence.LOW_CONFIDENCE  # the warning's threshold
    doubtful_steps: int = 60     # far_scope steps after a map below `confident`
    select: bool = True          # after a doubtful map: keep the trained weights' map where its distortion is lower


def loss_plateau(losses, window: int, min_drop: float) -> bool:
    """Whether a loss sequence has stopped falling: at least 2 * window values, and the mean of
    the last `window` is less than min_drop * |mean| below the mean of the `window` before."""
    if window < 1 or len(losses) < 2 * window:
        return False
    before = sum(losses[-2 * window:-window]) / window
    last = sum(losses[-window:]) / window
    return before - last < min_drop * abs(before)


def adaptive_tta(model, ops_a, ops_b, policy: TTAPolicy = TTAPolicy(), sample: int = 1000, lr: float = 1e-3,
                 seed: int = 0, partial_a=None, doubtful: bool = False):
    """(model, (F_a, F_b), info): test_time_adapt with the adaptive rule of `policy` instead of
    a fixed number of steps. info: tta_steps, tta_scope, tta_stop ("plateau" or "budget"),
    tta_loss_first, tta_loss_last (the sampled loss of the first and the last step).
    doubtful: the trained weights' map was below policy.confident, so the pair adapts
    far_scope for policy.doubtful_steps steps, whatever its first loss and without the plateau
    test."""
    tuned = copy.deepcopy(model).train()
    gen = torch.Generator().manual_seed(seed)
    stage = TTAStage(tuned, ops_a, ops_b, "last", sample, lr, gen, partial_a)
    losses = [stage.step()]
    scope, budget = policy.near_scope, policy.max_steps
    if doubtful or losses[0] > policy.far_loss:  # far from training: adapt the last block too, from here on
        scope, budget = policy.far_scope, policy.doubtful_steps if doubtful else policy.far_max_steps
    if scope != "last":
        stage = TTAStage(tuned, ops_a, ops_b, scope, sample, lr, gen, partial_a)
    stop = "budget"
    while len(losses) < budget:
        if not doubtful and loss_plateau(losses, policy.window, policy.min_drop):
            stop = "plateau"
            break
        losses.append(stage.step())
    info = dict(tta_steps=len(losses), tta_scope=scope, tta_stop=stop, tta_loss_first=round(losses[0], 3),
                tta_loss_last=round(losses[-1], 3))
    return tuned.eval(), stage.features(), info


class TTAStage:
    """Adam steps of the unsupervised loss on one scope of a model (adapted in place).

    step() takes one step and returns the loss of the weights it started from (the loss the
    step's gradient came from, on that step's vertex sample); features() -> (F_a, F_b) of the
    current weights. Scopes as in test_time_adapt; scope "last" is the projected fast path
    (_LastLayer)."""

    def __init__(self, tuned, ops_a, ops_b, scope: str, sample: int, lr: float, gen, partial_a=None):
        net = tuned.net
        self.tuned, self.ops_a, self.ops_b, self.sample, self.gen = tuned, ops_a, ops_b, sample, gen
        self.partial_a = partial_a
        if scope == "last":
            self.last = _LastLayer(tuned, ops_a, ops_b)
            self.params = list(net.last.parameters()) + list(tuned.solver.parameters())
        elif scope == "head":
            start = len(net.blocks) - 1
            with torch.no_grad():
                hid_a, hid_b = net.trunk(ops_a, start), net.trunk(ops_b, start)
            self.params = list(net.blocks[start:].parameters()) + list(net.last.parameters()) + \
                list(tuned.solver.parameters())
            self._feats = lambda: (net.head(hid_a, ops_a, start), net.head(hid_b, ops_b, start))
        elif scope == "all":
            self.params = list(tuned.parameters())
            self._feats = lambda: (tuned.features(ops_a), tuned.features(ops_b))
        else:
            raise FmatchError(f"unknown TTA scope '{scope}' (head, last, all)")
        self.scope, self.opt = scope, Adam(self.params, lr=lr)

    def step(self) -> float:
        if self.scope == "last":
            loss = self.last.loss(self.sample, self.gen, self.partial_a)
        else:
            F_a, F_b = self._feats()
            C_ab, C_ba = self.tuned.fmaps(F_a, F_b, self.ops_a, self.ops_b)
            # X = B (full), Y = A (possibly partial)
            loss, _ = pair_loss(F_b, F_a, C_ba, C_ab, sample_shape(self.ops_b, self.sample, self.gen),
                                sample_shape(self.ops_a, self.sample, self.gen), partial_y=self.partial_a)
        _adam_step(self.opt, loss, self.params)
        return float(loss.detach())

    def features(self):
        with torch.no_grad():
            return self.last.features() if self.scope == "last" else self._feats()


class Adam:
    """Adam (Kingma and Ba 2015) with torch.optim.Adam's update, for the few tensors TTA adapts.
    torch.optim's first optimiser in a process imports torch._dynamo (about 2 s here), which
    a one-pair `fmatch match --tta` would pay every time."""

    def __init__(self, params, lr: float = 1e-3, betas=(0.9, 0.999), eps: float = 1e-8):
        self.params, self.lr, self.betas, self.eps, self.t = list(params), lr, betas, eps, 0
        self.m = [torch.zeros_like(p) for p in self.params]
        self.v = [torch.zeros_like(p) for p in self.params]

    def zero_grad(self, set_to_none: bool = True):
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self):
        self.t += 1
        b1, b2 = self.betas
        c1, c2 = 1 - b1 ** self.t, 1 - b2 ** self.t
        for p, m, v in zip(self.params, self.m, self.v):
            if p.grad is None:
                continue
            m.mul_(b1).add_(p.grad, alpha=1 - b1)
            v.mul_(b2).addcmul_(p.grad, p.grad, value=1 - b2)
            p.addcdiv_(m, (v.sqrt() / c2 ** 0.5).add_(self.eps), value=-self.lr / c1)


def _adam_step(opt, loss, params):
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, 1.0)
    opt.step()


class _LastLayer:
    """The loss of the output layer and solver only. The output layer is linear, F = H W^T + b,
    so Phi^+ F = (Phi^+ H) W^T + (Phi^+ 1) b^T comes from (k, width) projections made once, and
    the loss needs F only on the sampled vertices: a step's cost does not depend on n."""

    def __init__(self, tuned, ops_a, ops_b):
        net = self.net = tuned.net
        self.tuned, self.ops_a, self.ops_b = tuned, ops_a, ops_b
        with torch.no_grad():
            self.hid = [net.trunk(o, len(net.blocks)) for o in (ops_a, ops_b)]          # (n, width) each
            self.proj = [(o.evecs_trans @ h, o.evecs_trans.sum(1)) for o, h in zip((ops_a, ops_b), self.hid)]

    def loss(self, sample, gen, partial_a):
        net, hid = self.net, self.hid
        W, bias = net.last.weight, net.last.bias                                   # (c, width), (c,)
        A_a, A_b = (P @ W.T + one[:, None] * bias[None, :] for P, one in self.proj)  # (k, c)
        C_ab, C_ba = self.tuned.fmaps_from_coefs(A_a, A_b, self.ops_a, self.ops_b)
        smp_b, smp_a = sample_shape(self.ops_b, sample, gen), sample_shape(self.ops_a, sample, gen)
        F_b, F_a = net.last(hid[1][smp_b.idx]), net.last(hid[0][smp_a.idx])   # (s, c): sampled rows only
        loss, _ = pair_loss(F_b, F_a, C_ba, C_ab, _local(smp_b), _local(smp_a), partial_y=partial_a)
        return loss

    def features(self):
        """Adapted features (n, c) of all vertices of A and B."""
        return self.net.last(self.hid[0]), self.net.last(self.hid[1])


def _local(smp):
    """The sample with its rows renumbered 0..s-1 (pair_loss indexes features by the sample;
    here they are already the sampled rows)."""
    return dataclasses.replace(smp, idx=torch.arange(smp.idx.numel(), device=smp.idx.device))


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
        return nn_query_both(normalize(F_a, dim=-1), normalize(F_b, dim=-1))  # cosine as distance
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


def coord_weight_for(model, weight: float = DEFAULT_COORD_WEIGHT) -> float:
    """The coordinate prior's weight a model's maps use: `weight` for a canonical-pose model
    (pose.uses_pose), 0 for any other (its inputs have no frame)."""
    return weight if uses_pose(model) else 0.0


def network_p2p(F_a, F_b, ops_a: ShapeOps, ops_b: ShapeOps, faces_b=None, max_targets: int = MAX_TARGETS,
                refine: int = DEFAULT_REFINE, feature_weight: float = DEFAULT_FEATURE_WEIGHT,
                bijective: bool = True, faces_a=None, sinkhorn: bool = True, step: int = REFINE_STEP,
                axes: int = DEFAULT_FEATURE_AXES, coord_weight: float = 0.0, coord_shift: bool = False,
                deform=(), aligned: bool = False):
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
    coordinates are already in B's frame (no heading test)."""
    maps = _network_maps(F_a, F_b, ops_a, ops_b, faces_b, max_targets, refine, feature_weight, bijective, faces_a,
                         sinkhorn, step, axes, coord_weight, coord_shift, aligned)
    if not deform or coord_weight <= 0:
        return maps[:3]
    X_a = maps[3]
    for m, w in deform:  # each stage runs the whole refinement again (one iteration at all k alone does worse)
        moved = dataclasses.replace(ops_a, xyz=smooth_displacement(X_a, ops_b.xyz[maps[0]], ops_a.evecs,
                                                                   ops_a.evecs_trans, m))
        maps = _network_maps(F_a, F_b, moved, ops_b, faces_b, max_targets, refine, feature_weight, bijective,
                             faces_a, sinkhorn, step, axes, w, False, True)
    return maps[:3]


def _network_maps(F_a, F_b, ops_a, ops_b, faces_b, max_targets, refine, feature_weight, bijective, faces_a,
                  sinkhorn, step, axes, coord_weight, coord_shift, aligned):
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
        P_a, P_b = torch.cat([unit(F_a, dim=-1), ca], 1), torch.cat([unit(F_b, dim=-1), cb], 1)  # (n, c + 3)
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
                                        mass_b=ops_b.mass if sinkhorn else None)
    return p2p_ab, C_ba, p2p_ba, X_a


class Matcher:
    """Loads a model once and matches many pairs (shared spectral cache)."""

    def __init__(self, model: str | None = None, method: str = "network", tta: int | str | None = None,
                 device="cpu", cache_dir=None, sample: int = 1000, k: int | None = None, tta_scope: str = "last",
                 refine: int = DEFAULT_REFINE, feature_weight: float = DEFAULT_FEATURE_WEIGHT, bijective: bool = True,
                 sinkhorn: bool = True, tta_policy: TTAPolicy | None = None,
                 coord_weight: float = DEFAULT_COORD_WEIGHT, partial_any_up: bool = PARTIAL_ANY_UP,
                 deform=DEFAULT_DEFORM, partial_deform: bool = PARTIAL_DEFORM,
                 partial_rigid: float | None = PARTIAL_RIGID, rigid_weight: float = PARTIAL_RIGID_WEIGHT,
                 partial_anchored: bool = PARTIAL_ANCHORED):
        """tta: "auto" (the adaptive rule, tta_policy or TTAPolicy()) or a fixed number of steps
        of scope tta_scope [default: DEFAULT_TTA]. partial_any_up: a canonical-pose model tries
        every principal axis of a partial A as up (pose.best_pose), not only its second. deform:
        the deformation refinement's stages for full pairs of a canonical-pose model with the
        coordinate prior on, both shapes up to MAX_TARGETS vertices (network_p2p; () or None: off);
        partial_deform: for a partial A too. partial_rigid: a partial A is registered rigidly onto
        B (rigid.py) and, where the fit's residual is below partial_rigid (B's vertex spacings),
        matched again with its moved coordinates weighing rigid_weight; None or 0: off.
        partial_anchored: where it does not place A, the anchored map of A's largest placed piece
        (anchors.py, _anchored); only with partial_rigid on."""
        self.method, self.device, self.cache_dir, self.sample = method, torch.device(device), cache_dir, sample
        self.tta_scope, self.refine, self.feature_weight, self.bijective = tta_scope, refine, feature_weight, bijective
        self.sinkhorn, self.tta_policy, self.coord_weight = sinkhorn, tta_policy or TTAPolicy(), coord_weight
        self.partial_any_up, self.deform = partial_any_up, tuple(tuple(st) for st in deform or ())
        self.partial_deform = partial_deform
        self.partial_rigid, self.rigid_weight = partial_rigid, rigid_weight
        self.partial_anchored = bool(partial_anchored)
        if method == "network":
            # model None or "auto": one of the installed shipped full-shape models per pair, chosen
            # by the pair loss (model_choice), and for a partial A one of the partial-shape models
            auto = model in (None, AUTO)
            installed = installed_models()
            full = [n for n in installed if n not in PARTIAL_MODELS] or ["faust"]
            parts = [n for n in installed if n in PARTIAL_MODELS] if auto else []
            loaded = {name: load_model(name, self.device) for name in (full + parts if auto else [model])}
            self.models = {n: loaded[n][0] for n in (full if auto else [model])}
            self.partial_models = {n: loaded[n][0] for n in parts} or self.models
            self.model, self.cfg = loaded[next(iter(self.models))]
            if len({int(cfg["k"]) for _, cfg in loaded.values()}) > 1:
                raise FmatchError("the shipped models use different numbers of eigenfunctions; choose one with --model")
            self.k = int(self.cfg["k"]) if k is None else k
            self.tta = DEFAULT_TTA if tta is None else tta
            if self.tta != "auto" and not (isinstance(self.tta, int) and self.tta >= 0):
                raise FmatchError(f"TTA '{tta}': expected 'auto' or a number of steps >= 0")
        elif method == "zoomout":
            self.model, self.cfg, self.k, self.tta = None, {}, k or 200, 0
        else:
            raise FmatchError(f"unknown method '{method}' (network, zoomout)")

    def _shape(self, path):
        """(mesh, ops, area): the area in the file's units (see mesh_area)."""
        mesh, shape, _ = load_shape(path, self.k, self.cache_dir)
        return mesh, shape, ShapeOps.from_shape(shape, self.device), mesh_area(mesh, shape.scale)

    def match(self, path_a, path_b, both: bool = False, partial: bool | None = None,
              coverage: bool | None = None) -> MatchResult:
        """p2p_ab (and p2p_ba with `both`). coverage: also find the region of B that A covers
        (coverage.coverage_mask) [default: for a partial A]."""
        t = {"start": time.perf_counter()}
        mesh_a, shape_a, ops_a, area_a = self._shape(path_a)
        mesh_b, shape_b, ops_b, area_b = self._shape(path_b)
        t["preprocess"] = time.perf_counter()
        area_ratio = float(area_a / max(area_b, 1e-30))
        if partial is None:
            partial = looks_partial(mesh_a, area_ratio)
        info = dict(vertices_a=mesh_a.n_original, vertices_b=mesh_b.n_original, method=self.method,
                    partial=bool(partial))
        if self.method == "zoomout":
            p2p_ab, p2p_ba, C_ba, solved = axiomatic.match_shapes(shape_a, shape_b, transport=not partial)
            p2p_ab, p2p_ba, C_ba = (torch.as_tensor(x) for x in (p2p_ab, p2p_ba, C_ba))
            info.update(solved)
            fit, anchored = self._placed(shape_a, shape_b, p2p_ab.numpy(), info) if partial and self.partial_rigid \
                else (None, None)
            # A placed on B: each vertex to its nearest vertex of B; else perhaps a piece of it
            placed = fit.nearest if fit is not None else anchored
            if placed is not None:
                p2p_ab, C_ba = self._as_map(placed, shape_a, shape_b, C_ba)
            t["network"] = t["map"] = time.perf_counter()
        else:
            diag_a = partial_diag(self.k, area_ratio) if partial else None
            if partial:  # A at B's scale, as the partial shapes of training (ShapeOps.at_area)
                ops_a = ops_a.at_area(min(area_ratio, 1.0))
            models = self.partial_models if partial else self.models
            any_up = bool(partial) and self.partial_any_up
            name, losses, ops_a, ops_b, pose = choose_model(models, ops_a, ops_b, diag_a, any_up_a=any_up)
            if losses is not None and len(losses) > 1:
                info["model_losses"] = losses
            info["model"] = name
            if pose is not None:  # the principal-axis frames the model matched in (pose.CANDIDATES)
                info["pose"] = dict(a=list(CANDIDATES[pose[0]]), b=list(CANDIDATES[pose[1]])) if not any_up else \
                    dict(a_up=up_name(pose[0]), b=list(CANDIDATES[pose[1]]))
            # one way for a partial A (no orthogonal map to average with) and for shapes over
            # MAX_TARGETS (there both directions' subset searches would double the map's time)
            large = searches_subset(ops_a.n, mesh_a.faces, MAX_TARGETS) or \
                searches_subset(ops_b.n, mesh_b.faces, MAX_TARGETS)
            bijective = self.bijective and not partial and not large
            # canonical-pose coordinates in the searches (reported with opts); a part is moved to its place
            coord = coord_weight_for(models[name], self.coord_weight)
            opts = dict(refine=self.refine, feature_weight=self.feature_weight, bijective=bijective,
                        sinkhorn=self.sinkhorn and bijective,  # the plan ends the both-ways refinement only
                        coord_weight=coord, coord_shift=bool(partial),
                        deform=[list(st) for st in self.deform]
                        if coord > 0 and not large and (self.partial_deform or not partial) else [])

            def read_map(F_a, F_b):
                with torch.no_grad():
                    p2p_ab, C_ba, p2p_ba = network_p2p(F_a, F_b, ops_a, ops_b, mesh_b.faces, faces_a=mesh_a.faces,
                                                       **opts)
                    if partial and self.partial_rigid:
                        p2p_ab, C_ba = self._rigid_rematch(F_a, F_b, ops_a, ops_b, shape_a, shape_b, mesh_a,
                                                           mesh_b, p2p_ab, C_ba, opts, info)
                    if both and p2p_ba is None:
                        p2p_ba = network_p2p(F_b, F_a, ops_b, ops_a, mesh_a.faces, **opts)[0]
                p2p_ab, p2p_ba = p2p_ab.cpu().numpy(), None if p2p_ba is None else p2p_ba.cpu().numpy()
                return p2p_ab, C_ba, p2p_ba, map_confidence(shape_a, shape_b, p2p_ab, p2p_ba)

            model, mapped, first, policy = models[name], None, None, self.tta_policy
            if self.tta == "auto" and (self.partial_rigid if partial else policy.confident is not None):
                # the trained weights' map first: kept where it is confident (full shapes) or where
                # the rigid registration placed A (a part); otherwise adapted
                with torch.no_grad():
                    F_a, F_b = model.features(ops_a), model.features(ops_b)
                t["network"] = time.perf_counter()
                mapped = read_map(F_a, F_b)
                if partial:
                    keep = info["rigid"]["used"] or info.get("anchored", {}).get("used", False)
                    stop = "rigid" if info["rigid"]["used"] else "anchored"
                else:
                    info["tta_confidence_first"] = mapped[3]["confidence"]
                    keep, stop = mapped[3]["confidence"] >= policy.confident, "confident"
                tta_info = dict(tta_steps=0, tta_scope=None, tta_stop=stop)
                if not keep:
                    first, mapped = mapped, None
                    model, (F_a, F_b), tta_info = adaptive_tta(model, ops_a, ops_b, policy, self.sample,
                                                               partial_a=diag_a, doubtful=not partial)
            elif self.tta == "auto":
                model, (F_a, F_b), tta_info = adaptive_tta(model, ops_a, ops_b, policy, self.sample,
                                                           partial_a=diag_a)
            else:
                model, (F_a, F_b) = test_time_adapt(model, ops_a, ops_b, self.tta, self.sample,
                                                    partial_a=diag_a, scope=self.tta_scope)
                tta_info = dict(tta_steps=self.tta, tta_scope=self.tta_scope if self.tta else None,
                                tta_stop="fixed")
            if mapped is None:
                t["network"] = time.perf_counter()
                mapped = read_map(F_a, F_b)
                if first is not None:  # a doubtful map (a part not placed) adapted: the two maps' distortions
                    d_first, d_adapted = map_distortions(shape_a, shape_b, (first[0], mapped[0]), partial=partial)
                    # a part's adapted map is written as it is: on 15 adapted validation parts the
                    # lower distortion scored 31.52 against 31.32 for the adapted map (docs/tta.md)
                    trained = policy.select and not partial and d_first < d_adapted
                    tta_info.update(tta_distortion_first=round(d_first, 4), tta_distortion=round(d_adapted, 4),
                                    tta_kept="trained" if trained else "adapted")
                    if trained:
                        mapped, model = first, models[name]
            p2p_ab, C_ba, p2p_ba, confident = mapped
            info.update(tta="auto" if self.tta == "auto" else "fixed", **tta_info, **opts, **model.learned())
            t["map"] = time.perf_counter()
        if self.method == "zoomout":
            p2p_ab, p2p_ba = p2p_ab.cpu().numpy(), None if p2p_ba is None else p2p_ba.cpu().numpy()
            confident = map_confidence(shape_a, shape_b, p2p_ab, p2p_ba)
        info.update(confident)
        t["confidence"] = time.perf_counter()
        res = MatchResult(p2p_ab=to_original(p2p_ab, mesh_a, mesh_b),
                          p2p_ba=None if p2p_ba is None else to_original(p2p_ba, mesh_b, mesh_a),
                          C_ba=C_ba.cpu().numpy(), info=info)
        if partial if coverage is None else coverage:  # by default for a partial A
            mask_b = coverage_mask(p2p_ab, mesh_b.vertices, mesh_b.faces,
                                   area_fraction=area_ratio if partial else None)
            res.coverage_b = mask_b[mesh_b.to_cleaned]
            info["coverage"] = dict(coverage_summary(mask_b, mesh_b.vertices, mesh_b.faces),
                                    vertices=int(res.coverage_b.sum()))  # of B's original vertices
        # network: TTA steps and the features; map: point-map extraction and refinement
        res.seconds = dict(preprocess=t["preprocess"] - t["start"], network=t["network"] - t["preprocess"],
                           map=t["map"] - t["network"], confidence=t["confidence"] - t["map"],
                           total=time.perf_counter() - t["start"])
        return res

    def _placed(self, shape_a, shape_b, p2p_ab: np.ndarray, info: dict):
        """(fit, anchored): the rigid.RigidFit that places A (cleaned vertices, in B's unit-area
        frame, file_frame_of) on B (rigid.register_part from the map p2p_ab's starts, the rotations
        only where these leave A off B, and the cube's turns at RIGID_POSITIONS places over B,
        rigid.position_starts, where the rotations do too), or None where its residual is not below
        self.partial_rigid; then (fit None) the anchored map of _anchored, from the same starts, or
        None. info["rigid"] says what happened."""
        X_a, X_b = file_frame_of(shape_a, shape_b), shape_b.vertices.astype(np.float64)
        starts, turns = map_starts(X_a, X_b, p2p_ab, shape_a.mass), turn_starts(X_a, X_b, p2p_ab)
        places = (position_starts(X_a, X_b, RIGID_POSITIONS),) if RIGID_POSITIONS else ()
        fit = register_part(X_a, X_b, starts, more=(turns, *places), enough=RIGID_ENOUGH)
        used = fit.residual < self.partial_rigid
        info["rigid"] = dict(residual=round(fit.residual, 4), start=fit.start, used=bool(used))
        if used:
            return fit, None
        return None, self._anchored(X_a, X_b, dict(starts, **turns), shape_a, shape_b, p2p_ab, info)

    def _anchored(self, X_a, X_b, starts: dict, shape_a, shape_b, p2p_ab: np.ndarray, info: dict):
        """(n_a,) the anchored map (anchors.anchored_map; cleaned vertices) of a partial A (points
        X_a in B's frame, B's X_b) that the rigid registration did not place, from A's largest
        piece placed on B (register_part trimmed to ANCHORED_KEEP, from every one of the rigid
        registration's starts), where its geodesic distortion is below ANCHORED_DISTORTION times
        p2p_ab's and it turns over less than ANCHORED_ORIENTATION of A (both read on the map of
        the first pass); a kept map is matched again from ANCHORED_SPREAD anchors spread over all
        of A (anchors.spread_map) and smoothed (_smoothed); else None. The piece's fit is searched
        again from ANCHORED_POSITIONS places over B (rigid.position_starts), and that fit's map
        replaces the first where its residual and its distortion are both lower. info["anchored"]
        says what happened."""
        if not self.partial_anchored:
            return None
        G_a, G_b = edge_graph(X_a, shape_a.faces), edge_graph(X_b, shape_b.faces)
        distortion_ab = distortion_of(X_a, G_a, G_b)
        fit = register_part(X_a, X_b, starts, keep=ANCHORED_KEEP, share=ANCHORED_SHARE)
        anchored, about = anchored_map(X_a, fit, G_a, G_b)
        distortion = distortion_ab(anchored)
        search = "starts"
        if ANCHORED_POSITIONS:
            other = register_part(X_a, X_b, position_starts(X_a, X_b, ANCHORED_POSITIONS),
                                  keep=ANCHORED_KEEP, share=ANCHORED_SHARE)
            if other.residual < fit.residual:
                moved, moved_about = anchored_map(X_a, other, G_a, G_b)
                moved_distortion = distortion_ab(moved)
                if moved_distortion < distortion:
                    fit, anchored, about, distortion, search = other, moved, moved_about, moved_distortion, "positions"
        before = distortion_ab(p2p_ab)
        turned = confidence.orientation(X_a, shape_a.faces, X_b, shape_b.faces, anchored)
        used = distortion < ANCHORED_DISTORTION * before and (turned is None or turned < ANCHORED_ORIENTATION)
        spread = 0
        if used:
            anchored, spread = spread_map(X_a, anchored, G_a, G_b, keep=placed_piece(fit, G_a), spread=ANCHORED_SPREAD)
        info["anchored"] = dict(about, search=search, residual=round(fit.residual, 4), spread=spread,
                                distortion=round(distortion, 4), distortion_before=round(before, 4),
                                orientation=None if turned is None else round(turned, 4), used=bool(used))
        return self._smoothed(anchored, shape_a, shape_b) if used else None

    @staticmethod
    def _smoothed(p2p_ab: np.ndarray, shape_a, shape_b) -> np.ndarray:
        """p2p_ab (cleaned vertices) through one-way ZoomOut over ANCHORED_ZOOM's eigenfunctions:
        the anchored map's per-vertex noise (graph distances are coarse) smoothed."""
        (k0, k1), k_max = ANCHORED_ZOOM, min(shape_a.evecs.shape[1], shape_b.evecs.shape[1])
        evecs_a, evecs_b, evecs_trans_a = (torch.as_tensor(np.asarray(x, dtype=np.float32))
                                           for x in (shape_a.evecs, shape_b.evecs, shape_a.evecs_trans))
        k0, k1 = min(k0, k_max), min(k1, k_max)
        C_ba = p2p_to_fmap(torch.as_tensor(p2p_ab), evecs_trans_a[:k0], evecs_b[:, :k0])
        p2p, _ = zoomout(C_ba, evecs_a, evecs_b, evecs_trans_a, k1, step=10,
                         faces_b=shape_b.faces if len(shape_b.faces) else None)
        return p2p.numpy()

    @staticmethod
    def _as_map(p2p_ab: np.ndarray, shape_a, shape_b, C_ba):
        """(p2p_ab, C_ba) tensors of the point map p2p_ab (cleaned vertices), C_ba of C_ba's size."""
        p2p = torch.as_tensor(p2p_ab, dtype=torch.int64)
        k_a, k_b = C_ba.shape
        C = p2p_to_fmap(p2p, torch.as_tensor(shape_a.evecs_trans[:k_a]), torch.as_tensor(shape_b.evecs[:, :k_b]))
        return p2p.to(C_ba.device), C.to(device=C_ba.device, dtype=C_ba.dtype)

    def _rigid_rematch(self, F_a, F_b, ops_a, ops_b, shape_a, shape_b, mesh_a, mesh_b, p2p_ab, C_ba, opts, info):
        """(p2p_ab, C_ba) of a partial A: where the rigid registration places A on B (_placed), the
        map searched again with A's placed coordinates (in the frame ops_b.xyz is in) weighing
        self.rigid_weight; else the anchored map where it is kept (_anchored); else the map as it is."""
        fit, anchored = self._placed(shape_a, shape_b, p2p_ab.cpu().numpy(), info)
        if fit is None:
            return (p2p_ab, C_ba) if anchored is None else self._as_map(anchored, shape_a, shape_b, C_ba)
        placed = fit.apply(file_frame_of(shape_a, shape_b))
        to_ops = np.linalg.lstsq(shape_b.vertices.astype(np.float64), ops_b.xyz.cpu().double().numpy(),
                                 rcond=None)[0]  # B's pose frame, if any
        moved = dataclasses.replace(ops_a, xyz=torch.as_tensor(placed @ to_ops, dtype=ops_a.xyz.dtype,
                                                               device=ops_a.xyz.device))
        again = dict(opts, coord_weight=self.rigid_weight, coord_shift=False, aligned=True, deform=[])
        p2p_ab, C_ba, _ = network_p2p(F_a, F_b, moved, ops_b, mesh_b.faces, faces_a=mesh_a.faces, **again)
        return p2p_ab, C_ba


def file_frame_of(shape_a, shape_b) -> np.ndarray:
    """(n_a, 3) float64 A's vertices in B's unit-area frame: the files' coordinates, centred and
    scaled as B's (spectral.normalise), so that A and B in one frame and units stay so."""
    x = shape_a.vertices.astype(np.float64) / shape_a.scale + shape_a.centre
    return (x - shape_b.centre) * shape_b.scale


def map_confidence(shape_a, shape_b, p2p_ab, p2p_ba=None) -> dict:
    """info entries for the map p2p_ab (cleaned vertices; p2p_ba when computed):
    confidence in [0, 1] and the raw residuals (confidence.py)."""
    res = confidence.shape_residuals(shape_a, shape_b, p2p_ab, p2p_ba)
    return dict(confidence=round(confidence.score(res), 4),
                residuals={n: None if v is None else round(v, 5) for n, v in res.items()})


def map_distortions(shape_a, shape_b, maps, sources: int = SOURCES, partial: bool = False) -> list[float]:
    """Each map p2p_ab's (cleaned vertices) geodesic distortion (anchors.distortion_of), from the
    same `sources` farthest points of A: two full shapes each in its own unit-area frame, a
    partial A in B's (file_frame_of)."""
    X_a = file_frame_of(shape_a, shape_b) if partial else shape_a.vertices.astype(np.float64)
    G_a, G_b = edge_graph(X_a, shape_a.faces), edge_graph(shape_b.vertices.astype(np.float64), shape_b.faces)
    distortion_ab = distortion_of(X_a, G_a, G_b, sources)
    return [distortion_ab(p2p) for p2p in maps]


def looks_partial(mesh_a, area_ratio: float) -> bool:
    """Whether A looks like a part of B: less than 90% of B's area and, for a mesh, an open
    surface (a closed A with less area is the same kind of shape at another scale)."""
    return area_ratio < 0.9 and (mesh_a.is_point_cloud or mesh_a.open_surface)


def mesh_area(mesh, scale: float | None = None) -> float:
    """Surface area in the file's units: the triangles' area for a mesh; for a point cloud the
    total lumped mass of its point-cloud Laplacian (robust-laplacian's tangent Delaunay
    triangles, an estimate of the area the points sample), so that a point cloud and a mesh
    compare. scale: the spectral unit-area scale of the shape (SpectralShape.scale, whose
    square is 1 / that mass), which saves building the Laplacian again."""
    from .mesh import face_areas
    from .spectral import laplacian

    if not mesh.is_point_cloud:
        return float(face_areas(mesh.vertices, mesh.faces).sum())
    if scale is not None:
        return float(1.0 / scale ** 2)
    return float(laplacian(mesh.vertices, mesh.faces)[1].sum())


# ----------------------------------------------------------------------------- batch


def resolve_pairs(pairs_path: str, data: str | None = None) -> list[tuple[str, str]]:
    """Pairs file lines 'A B': mesh paths (relative to the current folder or to the pairs
    file), or shape names looked up as DATA/off/<name>.off or DATA/<name>.<ext>."""
    from .io_maps import _rows, read_text
    from .mesh import MESH_EXTENSIONS

    toks, _ = _rows(pairs_path, read_text(pairs_path), 2, "pairs")
    base = os.path.dirname(os.path.abspath(pairs_path))

    def find(name):
        cands = [name, os.path.join(base, name)]
        if data:
            cands += [os.path.join(data, "off", name + ".off")]
            cands += [os.path.join(data, name + e) for e in MESH_EXTENSIONS] + [os.path.join(data, name)]
        for c in cands:
            if os.path.isfile(c):
                return c
        return name  # reported as a missing file when matched

    return [(find(a), find(b)) for a, b in toks]


def shard(items: list, spec: str | None) -> list:
    """'I/N' (1-based I) -> every N-th item starting at I-1."""
    if not spec:
        return items
    try:
        i, n = (int(x) for x in spec.split("/"))
        assert 1 <= i <= n
    except (ValueError, AssertionError):
        raise FmatchError(f"--shard '{spec}': expected I/N with 1 <= I <= N") from None
    return items[i - 1::n]


_worker = {}


def _init_worker(kwargs, partial=None):
    torch.set_num_threads(1)
    _worker["m"], _worker["partial"] = Matcher(**kwargs), partial


def _init_pool_worker(kwargs, partial=None):
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle (see run_batch)
    _init_worker(kwargs, partial)


def _run_pair(job):
    """Match one pair and write its outputs; returns (index, error or None, seconds, the map's
    confidence or None)."""
    from .io_maps import write_map

    idx, a, b, out, out_ba = job
    t0 = time.perf_counter()
    try:
        res = _worker["m"].match(a, b, both=out_ba is not None, partial=_worker.get("partial"))
        write_map(out, res.p2p_ab)
        if out_ba is not None:
            write_map(out_ba, res.p2p_ba)
        return idx, None, time.perf_counter() - t0, res.info["confidence"]
    except FmatchError as exc:
        return idx, str(exc), time.perf_counter() - t0, None
    except Exception as exc:  # one broken pair must not end the batch; it is reported with the rest
        return idx, f"internal error ({type(exc).__name__}: {str(exc)[:200]})", time.perf_counter() - t0, None


def batch_jobs(pairs, out_dir: str, ext: str = ".txt", both: bool = False):
    """(index, a, b, out path, out path of B -> A or None) for the pairs whose outputs are missing.

    Outputs are named from the file stems (<A>__<B>); two pairs whose different files would
    write one output (folders with the same file names) are an InputError, before any work."""
    from .errors import InputError
    from .io_maps import pair_output_name

    jobs, writer = [], {}
    for i, (a, b) in enumerate(pairs):
        out = os.path.join(out_dir, pair_output_name(a, b, ext))
        out_ba = os.path.join(out_dir, pair_output_name(b, a, ext)) if both else None
        repeat = out in writer and (out_ba is None or out_ba in writer)
        for path, src in ((out, (a, b)), (out_ba, (b, a))):
            if path is None:
                continue
            src = tuple(os.path.abspath(x) for x in src)
            if writer.setdefault(path, (i, src))[1] != src:
                j, other = writer[path]
                raise InputError(f"pairs {j + 1} and {i + 1} would both write {os.path.basename(path)} "
                                 f"({other[0]} -> {other[1]}, {src[0]} -> {src[1]}): outputs are named "
                                 "from the file names, so give the meshes distinct names")
        if repeat or (os.path.exists(out) and (out_ba is None or os.path.exists(out_ba))):
            continue  # a pair listed again, or done before
        jobs.append((i, a, b, out, out_ba))
    return jobs


def run_batch(jobs, matcher_kwargs: dict, n_jobs: int = 1, on_done=None, partial: bool | None = None) -> list[tuple]:
    """Run jobs with one model load per process; returns [(index, error, seconds, confidence)]. partial:
    Matcher.match's partial for every pair (None: detected per pair)."""
    results = []
    if n_jobs <= 1:
        _init_worker(matcher_kwargs, partial)
        for job in jobs:
            results.append(_run_pair(job))
            if on_done:
                on_done(results[-1])
        return results
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ex = ProcessPoolExecutor(max_workers=n_jobs, initializer=_init_pool_worker,
                             initargs=(matcher_kwargs, partial))
    try:
        futs = [ex.submit(_run_pair, j) for j in jobs]
        for f in as_completed(futs):
            results.append(f.result())
            if on_done:
                on_done(results[-1])
    except BaseException:
        # Ctrl-C (or a failure): pairs not started are dropped; those in flight finish, so
        # no half-written output is left (each output is written atomically)
        ex.shutdown(wait=True, cancel_futures=True)
        raise
    ex.shutdown(wait=True)
    return results
