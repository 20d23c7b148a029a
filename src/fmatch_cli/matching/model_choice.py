"""Which shipped model fits a pair: the one whose unsupervised loss on the pair is lowest.

Each model computes its features and both functional maps on the pair as it is (no
adaptation), and is scored by the training loss (bijectivity, orthogonality, coupling,
contrastive; the partial-shape form for a partial A) on one fixed vertex sample, the same
for every model. A model's loss is low on shapes like those it was trained on: on validation
pairs of training shapes (bench/model_choice.py) the FAUST model scores 56-139 on people
against the SMAL model's 434-670, and 760-1191 on animals against the SMAL model's 249-587
(docs/model-choice.md). A model with coordinate input in the canonical pose (pose.py) is
scored in the frames of A and B that give it the lowest loss, and matches in those frames.
"""
from __future__ import annotations

import torch

from ..geometry.pose import best_pose, uses_pose
from ..nn.losses import pair_loss, sample_shape
from ..settings import DEFAULTS

AUTO = "auto"  # the --model value that chooses per pair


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


def pair_losses(models: dict, ops_a, ops_b, partial_a=None, sample: int = DEFAULTS.model_choice.sample, seed: int = 0) -> dict:
    """{name: unsupervised loss of that model on the pair A, B} (pair_poses)."""
    return {n: v[0] for n, v in pair_poses(models, ops_a, ops_b, partial_a, sample, seed).items()}


def choose_model(models: dict, ops_a, ops_b, partial_a=None, any_up_a: bool = False,
                 sample: int = DEFAULTS.model_choice.sample) -> tuple:
    """(name, {name: loss} or None, ops_a, ops_b, pose, (F_a, F_b) or None): the model with the
    lowest pair loss, the shapes as it sees them and its features of them (pair_poses). One
    model without a pose to choose is taken as it is, with no losses or features computed."""
    if len(models) == 1 and not uses_pose(next(iter(models.values()))):
        return next(iter(models)), None, ops_a, ops_b, None, None
    scored = pair_poses(models, ops_a, ops_b, partial_a, sample, any_up_a=any_up_a)
    name = min(scored, key=lambda n: scored[n][0])
    return (name, {n: v[0] for n, v in scored.items()}) + scored[name][1:]
