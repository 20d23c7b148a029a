"""Which shipped model fits a pair: the one whose unsupervised loss on the pair is lowest.

Each model computes its features and both functional maps on the pair as it is (no
adaptation), and is scored by the training loss (bijectivity, orthogonality, coupling,
contrastive; the partial-shape form for a partial A) on one fixed vertex sample, the same
for every model. A model's loss is low on shapes like those it was trained on: on validation
pairs of training shapes (bench/model_choice.py) the FAUST model scores 56-139 on people
against the SMAL model's 434-670, and 760-1191 on animals against the SMAL model's 249-587
(docs/model-choice.md).
"""
from __future__ import annotations

import torch

from .losses import pair_loss, sample_shape

AUTO = "auto"
SAMPLE = 1000


@torch.no_grad()
def pair_losses(models: dict, ops_a, ops_b, partial_a=None, sample: int = SAMPLE, seed: int = 0) -> dict:
    """{name: unsupervised loss of that model on the pair A, B} (module docstring).
    partial_a: the diagonal target (k,) when A is a partial shape of B."""
    gen = torch.Generator().manual_seed(seed)
    smp_b, smp_a = sample_shape(ops_b, sample, gen), sample_shape(ops_a, sample, gen)
    losses = {}
    for name, model in models.items():
        F_a, F_b = model.features(ops_a), model.features(ops_b)
        C_ab, C_ba = model.fmaps(F_a, F_b, ops_a, ops_b)
        loss, _ = pair_loss(F_b, F_a, C_ba, C_ab, smp_b, smp_a, partial_y=partial_a)  # X = B, Y = A
        losses[name] = round(float(loss), 2)
    return losses


def choose_model(models: dict, ops_a, ops_b, partial_a=None) -> tuple[str, dict]:
    """(name of the model with the lowest pair loss, {name: loss})."""
    losses = pair_losses(models, ops_a, ops_b, partial_a)
    return min(losses, key=losses.get), losses
