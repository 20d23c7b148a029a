"""The match pipeline: a pair's state passed through a list of named stages.

    NETWORK = load, detect_partial, choose_model, features, network_map, place_part, reverse_map,
              confidence, adapt, coverage
    ZOOMOUT = load, detect_partial, axiomatic_map, confidence, coverage

Each stage is a function (state, settings) -> state, timed into state.seconds and so into
`fmatch match --json`. `features` adapts the model first where the TTA rule does not test the
trained weights' map; `adapt` adapts after that test, and then runs MAP_STAGES again.

Direction: p2p_ab (n_a,) gives for each vertex of A a vertex of B (what `fmatch match A B`
writes); C_ba (k, k) takes coefficients on B to A. Inside the pipeline maps index the cleaned
vertices (unit-area, centred shapes); the result indexes the user's original vertices.
"""
from __future__ import annotations

import collections
import dataclasses
import os
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import FmatchError
from ..fmaps import axiomatic
from ..fmaps.confidence import map_confidence, part_confidence
from ..fmaps.maps import searches_subset, to_original
from ..geometry.pose import CANDIDATES, up_name
from ..memory import reuse_freed_blocks
from ..nn.checkpoint import PARTIAL_MODELS, installed_models, load_model
from ..nn.diffusion_net import ShapeOps
from ..nn.losses import partial_diag
from ..settings import DEFAULTS, Settings
from ..spectral.preprocess import load_shape
from .coverage import coverage_mask, coverage_summary
from .model_choice import AUTO
from .model_choice import choose_model as pick_model
from .network_map import coord_weight_for, network_p2p
from .partial import as_map, looks_partial, map_distortions, mesh_area, placed, rigid_rematch
from .tta import adaptive_tta, test_time_adapt


@dataclass
class MatchResult:
    """One pair's maps. p2p_ab (n_a,): for each original vertex of A its vertex of B; p2p_ba
    (n_b,) the other way where it was computed; C_ba (k, k) the functional map B -> A
    coefficients; coverage_b (n_b,) bool, the part of B a partial A covers; info: what each
    stage decided (`fmatch match --json`); seconds: each stage's time and the total."""

    p2p_ab: np.ndarray
    p2p_ba: np.ndarray | None = None
    C_ba: np.ndarray | None = None
    coverage_b: np.ndarray | None = None
    seconds: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)

    @property
    def confidence(self) -> float:
        """In [0, 1]: the chance that the map's mean geodesic error x100 is below 5 (confidence.py)."""
        return self.info["confidence"]

    @property
    def coverage(self) -> np.ndarray | None:
        return self.coverage_b


@dataclass
class Shape:
    """One loaded input: the validated mesh, its spectral data, their torch view, its area in
    the file's units."""

    mesh: object
    spectral: object
    ops: ShapeOps
    area: float
    key: tuple | None = None  # (path, size, mtime) of a file input: what Matcher.reused keys on
    loaded_ops: ShapeOps | None = None  # ops as loaded (stages may replace ops: frames, a part's area)


def file_key(source) -> tuple | None:
    """(absolute path, size, mtime_ns) of a mesh file input; None for an in-memory mesh or a
    missing file (load reports it)."""
    if not isinstance(source, (str, os.PathLike)):
        return None
    try:
        st = os.stat(source)
    except OSError:
        return None
    return os.path.abspath(source), st.st_size, st.st_mtime_ns


@dataclass
class PairState:
    """What the stages read and write for one pair. Maps are torch tensors on cleaned vertices."""

    source_a: object
    source_b: object
    both: bool = False              # p2p_ba wanted
    partial: bool | None = None     # None: detected (detect_partial)
    coverage: bool | None = None    # None: for a partial A
    a: Shape | None = None
    b: Shape | None = None
    area_ratio: float = 1.0
    model_name: str | None = None
    model: object = None            # the model the features come from (adapted or not)
    diag_a: object = None           # a partial A's diagonal loss target (k,)
    map_opts: dict = field(default_factory=dict)   # network_p2p's options (REPORTED_OPTIONS go into info)
    test_first: bool = False        # the TTA rule reads the trained weights' map before adapting
    trained_features: tuple | None = None  # (F_a, F_b) of the trained weights, from choose_model
    F_a: object = None
    F_b: object = None
    p2p_ab: object = None
    p2p_ba: object = None
    C_ba: object = None
    confident: dict = field(default_factory=dict)  # confidence and residuals of the map
    tta_info: dict = field(default_factory=dict)
    coverage_b: np.ndarray | None = None
    info: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)


class Matcher:
    """Loads the models once and matches many pairs (shared spectral cache). The last
    `reuse` file inputs stay in memory, loaded and with the trained weights' features of a
    model without frames to choose, so that a shape in many pairs is prepared once.

    model: a shipped model name, a checkpoint path, or "auto" / None (per pair the shipped model
    that fits it, model_choice.py); method "network" or "zoomout" (no trained model); tta:
    "auto" (the adaptive rule of settings.tta) or a fixed number of steps of settings.tta.scope;
    settings: settings.Settings (every tuned value) [default: Settings()]."""

    def __init__(self, model: str | None = None, method: str = "network", tta: int | str | None = None,
                 device="cpu", cache_dir=None, k: int | None = None, settings: Settings | None = None,
                 reuse: int = 16):
        reuse_freed_blocks()  # memory.py: no fresh pages for every search block
        self.method, self.device, self.cache_dir = method, torch.device(device), cache_dir
        self.reuse, self._reused = reuse, collections.OrderedDict()  # key -> Shape or (F,)
        self.settings = DEFAULTS if settings is None else settings
        if method == "network":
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
            self.tta = "auto" if tta is None else tta
            if self.tta != "auto" and not (isinstance(self.tta, int) and not isinstance(self.tta, bool)
                                           and self.tta >= 0):
                raise FmatchError(f"TTA '{tta}': expected 'auto' or a number of steps >= 0")
            self.stages = NETWORK
        elif method == "zoomout":
            self.model, self.cfg, self.k, self.tta = None, {}, k or 200, 0
            self.stages = ZOOMOUT
        else:
            raise FmatchError(f"unknown method '{method}' (network, zoomout)")

    def reused(self, key, make):
        """make()'s value, kept for the last `reuse` keys (None: not kept)."""
        if key is None or self.reuse <= 0:
            return make()
        if key in self._reused:
            self._reused.move_to_end(key)
            return self._reused[key]
        value = self._reused[key] = make()
        while len(self._reused) > self.reuse * 2:  # a shape and one model's features each
            self._reused.popitem(last=False)
        return value

    def trained_features(self, name: str, shape: Shape, ops) -> torch.Tensor:
        """The trained weights' features (n, c) of ops, one of shape's: kept with the shape
        (reused) where ops are the shape's as loaded (no frames, not rescaled as a part)."""
        model = self.models[name] if name in self.models else self.partial_models[name]
        with torch.no_grad():
            return self.reused(None if ops is not shape.loaded_ops or shape.key is None else ("features", name, shape.key),
                               lambda: model.features(ops))

    def match(self, a, b, both: bool = False, partial: bool | None = None,
              coverage: bool | None = None) -> MatchResult:
        """p2p_ab (and p2p_ba with `both`) of inputs a, b: mesh paths, trimesh.Trimesh, (vertices,
        faces) arrays or vertices alone (a point cloud). partial: A is a part of B [default:
        detected]; coverage: also find the region of B that A covers [default: for a partial A]."""
        state = PairState(a, b, both=both, partial=partial, coverage=coverage)
        start = time.perf_counter()
        for stage in self.stages:
            state = timed(stage, state, self)
        state.seconds["total"] = time.perf_counter() - start
        return result(state)


def timed(stage, state: PairState, matcher: Matcher) -> PairState:
    """Run one stage, adding its seconds to state.seconds[stage name]."""
    t = time.perf_counter()
    state = stage(state, matcher)
    state.seconds[stage.__name__] = state.seconds.get(stage.__name__, 0.0) + time.perf_counter() - t
    return state


def result(state: PairState) -> MatchResult:
    """The pair's MatchResult, its maps on the user's original vertices."""
    mesh_a, mesh_b = state.a.mesh, state.b.mesh
    p2p_ab = state.p2p_ab.cpu().numpy()
    p2p_ba = None if state.p2p_ba is None else state.p2p_ba.cpu().numpy()
    return MatchResult(p2p_ab=to_original(p2p_ab, mesh_a, mesh_b),
                       p2p_ba=None if p2p_ba is None else to_original(p2p_ba, mesh_b, mesh_a),
                       C_ba=state.C_ba.cpu().numpy(), coverage_b=state.coverage_b, info=state.info,
                       seconds=state.seconds)


# ----------------------------------------------------------------------------- stages


def load(state: PairState, m: Matcher) -> PairState:
    """Read, validate and preprocess both inputs (cached spectral stage)."""
    def shape(source):
        p, key = m.settings.partial, file_key(source)

        def make():
            mesh, spectral, _ = load_shape(source, m.k, m.cache_dir, inward=p.inward_volume,
                                           min_boundary=p.min_boundary)
            ops = ShapeOps.from_shape(spectral, m.device)
            return Shape(mesh, spectral, ops, mesh_area(mesh, spectral.scale), key, ops)
        return dataclasses.replace(m.reused(None if key is None else ("shape",) + key, make))  # stages replace ops

    state.a, state.b = shape(state.source_a), shape(state.source_b)
    return state


def detect_partial(state: PairState, m: Matcher) -> PairState:
    """A's area against B's, and whether A is taken as a part of B (looks_partial)."""
    state.area_ratio = float(state.a.area / max(state.b.area, 1e-30))
    if state.partial is None:
        state.partial = looks_partial(state.a.mesh, state.area_ratio, m.settings.partial.area_ratio,
                                      m.settings.partial.min_boundary)
    state.info.update(vertices_a=state.a.mesh.n_original, vertices_b=state.b.mesh.n_original, method=m.method,
                      partial=bool(state.partial), area_ratio=round(state.area_ratio, 4),
                      boundary_a=round(state.a.mesh.longest_boundary, 4))
    return state


def choose_model(state: PairState, m: Matcher) -> PairState:
    """The model (the one given, or the shipped model that fits the pair: model_choice.py), the
    frames it matches in, and the network map's options for the pair."""
    s, info = m.settings, state.info
    if state.partial:  # A at B's scale, as the partial shapes of training (ShapeOps.at_area)
        state.diag_a = partial_diag(m.k, state.area_ratio)
        state.a.ops = state.a.ops.at_area(min(state.area_ratio, 1.0))
    models = m.partial_models if state.partial else m.models
    any_up = bool(state.partial) and s.pose.partial_any_up
    def trained(name, ops):  # reused where a shape is in several pairs (Matcher.trained_features)
        return m.trained_features(name, state.a if ops is state.a.ops else state.b, ops)

    name, scores, state.a.ops, state.b.ops, pose, state.trained_features = pick_model(
        models, state.a.ops, state.b.ops, state.diag_a, any_up_a=any_up, sample=s.model_choice.sample,
        evals=(state.a.spectral.evals, state.b.spectral.evals), eigenvalues=s.model_choice.eigenvalues,
        features=trained, by_template=s.model_choice.partial_by_template)
    if scores is not None and len(scores) > 1:  # spectral distances, or losses (a partial A chosen by loss)
        by_loss = state.diag_a is not None and not s.model_choice.partial_by_template
        info["model_losses" if by_loss else "model_distances"] = scores
    info["model"] = state.model_name = name
    state.model = models[name]
    if pose is not None:  # the principal-axis frames the model matched in (pose.CANDIDATES)
        info["pose"] = dict(a=list(CANDIDATES[pose[0]]), b=list(CANDIDATES[pose[1]])) if not any_up else \
            dict(a_up=up_name(pose[0]), b=list(CANDIDATES[pose[1]]))
    state.map_opts = map_options(state, m)
    return state


def map_options(state: PairState, m: Matcher) -> dict:
    """network_p2p's options: one way for a partial A (no orthogonal map to average with) and
    for shapes over refine.max_targets (there both directions' subset searches would double the
    map's time); canonical-pose coordinates in the searches for a coordinate-input model, and
    the deformation refinement for its full pairs; the searches' settings (refine.*)."""
    r, pose = m.settings.refine, m.settings.pose
    search = dict(step=r.step, axes=r.feature_axes, max_targets=r.max_targets, transport_eps=r.transport_eps,
                  transport_iters=r.transport_iters)
    large = searches_subset(state.a.ops.n, state.a.mesh.faces, r.max_targets) or \
        searches_subset(state.b.ops.n, state.b.mesh.faces, r.max_targets)
    bijective = r.both_ways and not state.partial and not large
    coord = coord_weight_for(state.model, pose.coord_weight)
    deform = pose.deform and coord > 0 and not large and (pose.partial_deform or not state.partial)
    return dict(refine=r.start, feature_weight=r.feature_weight, bijective=bijective,
                sinkhorn=r.transport and bijective,  # the plan ends the both-ways refinement only
                coord_weight=coord, coord_shift=bool(state.partial),
                deform=[list(st) for st in pose.deform_stages] if deform else [], stage_transport=pose.stage_transport,
                **search)


REPORTED_OPTIONS = ("refine", "feature_weight", "bijective", "sinkhorn", "coord_weight", "coord_shift", "deform")


def features(state: PairState, m: Matcher) -> PairState:
    """The network's features of both shapes: of the trained weights (from choose_model's pass
    where it made one) with --tta 0, for a part without tta.partial_adapt, and where the TTA
    rule reads their map first (a full pair with the confidence test; a part with the rigid
    registration), else of the weights adapted by the rule or by a fixed number of steps."""
    t = m.settings.tta
    state.test_first = m.tta == "auto" and bool(m.settings.partial.rigid if state.partial
                                                 else t.confident is not None)
    ops_a, ops_b = state.a.ops, state.b.ops
    kept_part = m.tta == "auto" and bool(state.partial) and not t.partial_adapt  # a part is never adapted
    if state.test_first or m.tta == 0 or kept_part:
        if state.trained_features is not None:  # computed by choose_model: the same forward pass
            state.F_a, state.F_b = state.trained_features
        else:
            state.F_a = m.trained_features(state.model_name, state.a, ops_a)
            state.F_b = m.trained_features(state.model_name, state.b, ops_b)
        if m.tta == 0 or (kept_part and not state.test_first):
            state.tta_info = dict(tta_steps=0, tta_scope=None, tta_stop="fixed" if m.tta == 0 else "partial")
    elif m.tta == "auto":
        state.model, (state.F_a, state.F_b), state.tta_info = adaptive_tta(state.model, ops_a, ops_b, t,
                                                                            partial_a=state.diag_a)
    else:
        state.model, (state.F_a, state.F_b) = test_time_adapt(state.model, ops_a, ops_b, m.tta, t.sample, t.lr,
                                                              partial_a=state.diag_a, scope=t.scope)
        state.tta_info = dict(tta_steps=m.tta, tta_scope=t.scope, tta_stop="fixed")
    return state


def network_map(state: PairState, m: Matcher) -> PairState:
    """p2p_ab, C_ba (and p2p_ba when refined both ways) from the features (network_p2p)."""
    with torch.no_grad():
        state.p2p_ab, state.C_ba, state.p2p_ba = network_p2p(
            state.F_a, state.F_b, state.a.ops, state.b.ops, state.b.mesh.faces, faces_a=state.a.mesh.faces,
            **state.map_opts)
    return state


def place_part(state: PairState, m: Matcher) -> PairState:
    """A partial A placed on B: the map searched again with its rigidly placed coordinates, or
    the anchored map of its largest piece (partial.rigid_rematch); full pairs pass."""
    if state.partial and m.settings.partial.rigid:
        with torch.no_grad():
            state.p2p_ab, state.C_ba = rigid_rematch(
                state.F_a, state.F_b, state.a.ops, state.b.ops, state.a.spectral, state.b.spectral, state.a.mesh,
                state.b.mesh, state.p2p_ab, state.C_ba, state.map_opts, state.info,
                m.settings.partial, scoring=(m.settings.confidence, state.area_ratio))
    return state


def reverse_map(state: PairState, m: Matcher) -> PairState:
    """p2p_ba where it was asked for and the refinement did not give it."""
    if state.both and state.p2p_ba is None:
        with torch.no_grad():
            state.p2p_ba = network_p2p(state.F_b, state.F_a, state.b.ops, state.a.ops, state.a.mesh.faces,
                                       **state.map_opts)[0]
    return state


def confidence(state: PairState, m: Matcher) -> PairState:
    """The map's confidence and residuals (confidence.py), with the offset of the model that made
    it; a partial A's from its own residuals (part_confidence)."""
    p2p_ab, made_by = state.p2p_ab.cpu().numpy(), "zoomout" if m.method == "zoomout" else state.model_name
    if state.partial:  # its own residuals and model (confidence.part_confidence)
        p = m.settings.partial
        distortion = map_distortions(state.a.spectral, state.b.spectral, [p2p_ab], p.distortion_sources,
                                     partial=True, neighbours=p.graph_neighbours)[0]
        state.confident = part_confidence(state.a.spectral, state.b.spectral, p2p_ab, state.area_ratio,
                                          distortion, m.settings.confidence, model=made_by)
        return state
    p2p_ba = None if state.p2p_ba is None else state.p2p_ba.cpu().numpy()
    state.confident = map_confidence(state.a.spectral, state.b.spectral, p2p_ab, p2p_ba,
                                     m.settings.confidence, model=made_by)
    return state


MAP_STAGES = (network_map, place_part, reverse_map, confidence)


def adapt(state: PairState, m: Matcher) -> PairState:
    """Where the TTA rule read the trained weights' map first: keep it where it is confident (a
    full pair), placed (a part; any part without tta.partial_adapt), or doubtful but made by a
    model outside tta.doubtful_models (its name, or a checkpoint's file stem; written with the
    warning); else adapt the model (adaptive_tta), map again (MAP_STAGES) and, for a full pair
    with tta.select, keep the less distorted of the two maps. An adapted full pair reports the
    lower of the two maps' confidences: adaptation lowers the residuals it is trained on whether
    or not the map improves. Then the info of the adaptation, the map
    options and the model's lambda and gamma."""
    t, info = m.settings.tta, state.info
    if state.test_first:
        if state.partial:
            rigid, anchored = info["rigid"]["used"], (info.get("anchored") or {}).get("used", False)
            keep = rigid or anchored or not t.partial_adapt
            stop = "rigid" if rigid else "anchored" if anchored else "partial"
        else:
            info["tta_confidence_first"] = state.confident["confidence"]
            keep, stop = state.confident["confidence"] >= t.confident, "confident"
            made_by = os.path.splitext(os.path.basename(str(state.model_name)))[0]  # a shipped name or a file's stem
            if not keep and (t.doubtful_steps == 0 or made_by not in t.doubtful_models):
                keep, stop = True, "doubtful"  # written as it is, with the warning
        state.tta_info = dict(tta_steps=0, tta_scope=None, tta_stop=stop)
        if not keep:
            trained, first = state.model, (state.p2p_ab, state.C_ba, state.p2p_ba, state.confident)
            state.model, (state.F_a, state.F_b), state.tta_info = adaptive_tta(
                trained, state.a.ops, state.b.ops, t, partial_a=state.diag_a, doubtful=not state.partial)
            for stage in MAP_STAGES:
                state = stage(state, m)
            d_first, d_adapted = map_distortions(state.a.spectral, state.b.spectral,
                                                 (first[0].cpu().numpy(), state.p2p_ab.cpu().numpy()),
                                                 m.settings.partial.distortion_sources, partial=state.partial,
                                                 neighbours=m.settings.partial.graph_neighbours)
            # a part's adapted map is written as it is (docs/tta.md: the lower distortion did not
            # pick the better map on the adapted validation parts)
            keep_trained = t.select and not state.partial and d_first < d_adapted
            state.tta_info.update(tta_distortion_first=round(d_first, 4), tta_distortion=round(d_adapted, 4),
                                  tta_kept="trained" if keep_trained else "adapted")
            if not state.partial:
                state.tta_info["tta_confidence_adapted"] = state.confident["confidence"]
            if keep_trained:
                (state.p2p_ab, state.C_ba, state.p2p_ba, state.confident), state.model = first, trained
            elif not state.partial:
                state.confident = dict(state.confident, confidence=min(state.confident["confidence"],
                                                                       first[3]["confidence"]))
    info.update(tta="auto" if m.tta == "auto" else "fixed", **state.tta_info,
                **{k: state.map_opts[k] for k in REPORTED_OPTIONS}, **state.model.learned())
    return state


def axiomatic_map(state: PairState, m: Matcher) -> PairState:
    """--method zoomout: the axiomatic map (axiomatic.match_shapes); a partial A placed on B
    rigidly goes to its nearest vertices of B, else perhaps the anchored map of a piece."""
    shape_a, shape_b = state.a.spectral, state.b.spectral
    p2p_ab, p2p_ba, C_ba, solved = axiomatic.match_shapes(shape_a, shape_b, transport=not state.partial,
                                                          max_targets=m.settings.refine.max_targets,
                                                          **axiomatic.match_options(m.settings.axiomatic))
    state.p2p_ab, state.p2p_ba, state.C_ba = (torch.as_tensor(x) for x in (p2p_ab, p2p_ba, C_ba))
    state.info.update(solved)
    if state.partial and m.settings.partial.rigid:
        fit, anchored = placed(shape_a, shape_b, state.p2p_ab.numpy(), state.info, m.settings.partial,
                               scoring=(m.settings.confidence, state.area_ratio))
        chosen = fit.nearest if fit is not None else anchored
        if chosen is not None:
            state.p2p_ab, state.C_ba = as_map(chosen, shape_a, shape_b, state.C_ba)
    return state


def coverage(state: PairState, m: Matcher) -> PairState:
    """The region of B a partial A covers (coverage.coverage_mask), by default for a partial A;
    the map's confidence into info."""
    state.info.update(state.confident)
    wanted = state.partial if state.coverage is None else state.coverage
    if wanted:
        mesh_b, c = state.b.mesh, m.settings.coverage
        mask_b = coverage_mask(state.p2p_ab.cpu().numpy(), mesh_b.vertices, mesh_b.faces,
                               area_fraction=state.area_ratio if state.partial else None, factor=c.factor,
                               min_piece=c.min_piece)
        state.coverage_b = mask_b[mesh_b.to_cleaned]
        state.info["coverage"] = dict(coverage_summary(mask_b, mesh_b.vertices, mesh_b.faces),
                                      vertices=int(state.coverage_b.sum()))  # of B's original vertices
    return state


NETWORK = (load, detect_partial, choose_model, features, network_map, place_part, reverse_map, confidence, adapt,
           coverage)
ZOOMOUT = (load, detect_partial, axiomatic_map, confidence, coverage)
