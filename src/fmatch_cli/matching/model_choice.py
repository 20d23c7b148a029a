"""Which shipped model fits a pair.

Two whole shapes: the model whose training shapes have the nearest Laplacian spectra
(`signature`: the log of the first unit-area eigenvalues over their index, Weyl's law, so that
each is near 0 on any shape). The spectrum is intrinsic and holds under remeshing, decimation,
density and pose; the reference signatures of each shipped model's training shapes ship in
models/signatures.json (bench/model_signatures.py). On validation shapes no model saw in that
form (experiments/spectral_choice.py: remeshed, decimated, subdivided, noisy, turned training
shapes with their own subject left out, SHREC'16's TOSCA shapes, the CC0 body) every person
and every animal was routed to its kind's model (docs/model-choice.md).

A partial A (its spectrum is not a whole shape's): the partial form of the model whose training
spectra are nearest B's (B is a whole shape; settings model_choice.partial_by_template), or
else the partial-shape model whose unsupervised loss on the pair is lowest
(docs/model-choice.md). For the loss, each model computes its
features and both functional maps on the pair as it is (no adaptation), and is scored by the
training loss in its partial-shape form on one fixed vertex sample, the same for every model.
A model with coordinate input in the canonical pose (pose.py) is scored in the frames of A and
B that give it the lowest loss, and matches in those frames (for two whole shapes too).
"""
from __future__ import annotations

import functools
import json
import os

import numpy as np
import torch

from ..errors import FmatchError
from ..geometry.pose import best_pose, uses_pose
from ..nn.checkpoint import SHIPPED_DIR
from ..nn.losses import pair_loss, sample_shape
from ..settings import DEFAULTS

AUTO = "auto"  # the --model value that chooses per pair
SIGNATURES = os.path.join(SHIPPED_DIR, "signatures.json")  # {"models": {name: [[eigenvalues]]}}


def signature(evals, n: int = DEFAULTS.model_choice.eigenvalues) -> np.ndarray:
    """(n,) log(lambda_i / i), i = 1..n, of a unit-area shape's Laplacian eigenvalues (evals (k,),
    ascending, lambda_0 = 0 first)."""
    lam = np.asarray(evals, dtype=np.float64)[1:n + 1]
    if lam.shape[0] < n:
        raise FmatchError(f"the model choice needs {n + 1} eigenvalues, the shape has {lam.shape[0] + 1}")
    return np.log(np.maximum(lam, 1e-12) / np.arange(1, n + 1))


@functools.lru_cache(maxsize=4)
def reference_evals(path: str = SIGNATURES) -> dict:
    """{model name: (m, k) eigenvalues of its m training shapes} from the shipped file."""
    try:
        with open(path) as fh:
            return {name: np.asarray(v, dtype=np.float64) for name, v in json.load(fh)["models"].items()}
    except (OSError, ValueError, KeyError, TypeError):
        raise FmatchError(f"{path}: the model choice's reference spectra are missing or corrupt; "
                          "choose a model with --model") from None


def spectral_distances(names, evals_a, evals_b, n: int = DEFAULTS.model_choice.eigenvalues,
                       path: str = SIGNATURES) -> dict:
    """{name: distance}: for each model the distance of A's and of B's signature to the nearest
    signature of that model's training shapes, summed (a partial model `X_partial` is referred
    to X's shapes)."""
    ref = reference_evals(path)
    sig_a, sig_b = signature(evals_a, n), signature(evals_b, n)
    out = {}
    for name in names:
        base = name[:-len("_partial")] if name.endswith("_partial") else name
        if base not in ref:
            raise FmatchError(f"{path}: no reference spectra for model '{name}'; choose a model with --model")
        R = np.stack([signature(e, n) for e in ref[base]])
        out[name] = round(float(np.linalg.norm(R - sig_a, axis=1).min() + np.linalg.norm(R - sig_b, axis=1).min()), 4)
    return out


@torch.no_grad()
def pair_poses(models: dict, ops_a, ops_b, partial_a=None, sample: int = DEFAULTS.model_choice.sample, seed: int = 0,
               any_up_a: bool = False) -> dict:
    """{name: (loss, ops_a, ops_b, pose, (F_a, F_b))}: each model's unsupervised loss on the pair
    A, B (module docstring), the shapes as that model sees them and its features of them (n, c)
    each. For a canonical-pose model
    (pose.py) the loss is the lowest over the 2 x 2 frame pairs (6 x 2 with any_up_a: any
    principal axis of A up, pose.best_pose), pose = (frame of A, frame of B); otherwise pose is
    None. partial_a: the diagonal target (k,) when A is a partial shape of B."""
    gen = torch.Generator().manual_seed(seed)
    smp_b, smp_a = sample_shape(ops_b, sample, gen), sample_shape(ops_a, sample, gen)

    def loss_fn(model, F_a, F_b, o_a, o_b):
        C_ab, C_ba = model.fmaps(F_a, F_b, o_a, o_b)
        return pair_loss(F_b, F_a, C_ba, C_ab, smp_b, smp_a, partial_y=partial_a)[0]  # X = B, Y = A

    out = {}
    for name, model in models.items():
        if uses_pose(model):
            o_a, o_b, loss, pose, feats = best_pose(model, ops_a, ops_b, loss_fn, any_up_a, with_features=True)
        else:
            o_a, o_b, pose = ops_a, ops_b, None
            feats = (model.features(ops_a), model.features(ops_b))
            loss = float(loss_fn(model, *feats, ops_a, ops_b))
        out[name] = (round(float(loss), 2), o_a, o_b, pose, feats)
    return out


def pair_losses(models: dict, ops_a, ops_b, partial_a=None, sample: int = DEFAULTS.model_choice.sample,
                seed: int = 0) -> dict:
    """{name: unsupervised loss of that model on the pair A, B} (pair_poses)."""
    return {n: v[0] for n, v in pair_poses(models, ops_a, ops_b, partial_a, sample, seed).items()}


def choose_model(models: dict, ops_a, ops_b, partial_a=None, any_up_a: bool = False,
                 sample: int = DEFAULTS.model_choice.sample, evals=None,
                 eigenvalues: int = DEFAULTS.model_choice.eigenvalues, features=None,
                 by_template: bool = DEFAULTS.model_choice.partial_by_template) -> tuple:
    """(name, {name: score} or None, ops_a, ops_b, pose, (F_a, F_b) or None): the model that
    fits the pair, the shapes as it sees them and its features of them (pair_poses).

    evals = (evals_a, evals_b) and two whole shapes (partial_a None): the model with the nearest
    training spectra (spectral_distances; the scores are distances), then only its frames
    chosen; a partial A with by_template: the same, from B's spectrum alone (the template is a
    whole shape). Otherwise (a partial A, or no evals) the model with the lowest pair loss
    (scores: losses). One model without a pose to choose is taken as it is, nothing computed.
    features(name, ops) -> (n, c): the trained weights' features of ops_a or ops_b where the
    chosen model has no frames to choose [default: computed here]."""
    if len(models) == 1 and not uses_pose(next(iter(models.values()))):
        return next(iter(models)), None, ops_a, ops_b, None, None
    if evals is not None and (partial_a is None or by_template) and len(models) > 1:
        evals_a, evals_b = evals if partial_a is None else (evals[1], evals[1])  # a part: B's spectrum
        scores = spectral_distances(list(models), evals_a, evals_b, n=eigenvalues)
        name = min(scores, key=scores.get)
        model = models[name]
        if uses_pose(model):  # its frames: the lowest loss (pair_poses)
            return (name, scores) + pair_poses({name: model}, ops_a, ops_b, partial_a, sample,
                                               any_up_a=any_up_a)[name][1:]
        with torch.no_grad():
            feats = features or (lambda _, ops: model.features(ops))
            return name, scores, ops_a, ops_b, None, (feats(name, ops_a), feats(name, ops_b))
    scored = pair_poses(models, ops_a, ops_b, partial_a, sample, any_up_a=any_up_a)
    name = min(scored, key=lambda n: scored[n][0])
    return (name, {n: v[0] for n, v in scored.items()}) + scored[name][1:]
