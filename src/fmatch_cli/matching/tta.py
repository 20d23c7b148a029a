"""Test-time adaptation: Adam steps of the unsupervised loss on one pair, and the adaptive rule.

Scopes: "all" adapts every weight; "head" the last DiffusionNet block, the output layer and the
solver (lambda, gamma) on hidden features of the first blocks computed once (a step about four
times cheaper); "last" the output layer and the solver on the hidden features of all blocks,
projected once (_LastLayer: a step's cost does not depend on n).
"""
from __future__ import annotations

import copy
import dataclasses

import torch

from ..errors import FmatchError
from ..nn.losses import pair_loss, sample_shape
from ..settings import DEFAULTS, TTASettings


def test_time_adapt(model, ops_a, ops_b, steps: int, sample: int = DEFAULTS.tta.sample,
                    lr: float = DEFAULTS.tta.lr, seed: int = 0, partial_a=None, scope: str = DEFAULTS.tta.scope):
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


def loss_plateau(losses, window: int, min_drop: float) -> bool:
    """Whether a loss sequence has stopped falling: at least 2 * window values, and the mean of
    the last `window` is less than min_drop * |mean| below the mean of the `window` before."""
    if window < 1 or len(losses) < 2 * window:
        return False
    before = sum(losses[-2 * window:-window]) / window
    last = sum(losses[-window:]) / window
    return before - last < min_drop * abs(before)


def adaptive_tta(model, ops_a, ops_b, policy: TTASettings = DEFAULTS.tta, seed: int = 0, partial_a=None,
                 doubtful: bool = False):
    """(model, (F_a, F_b), info): test_time_adapt with the adaptive rule of `policy` (settings.TTASettings:
    the first loss picks the scope and budget, the plateau test ends it) instead of a fixed number of
    steps; policy.sample vertices per shape, Adam at policy.lr. info: tta_steps, tta_scope, tta_stop ("plateau" or "budget"),
    tta_loss_first, tta_loss_last (the sampled loss of the first and the last step).
    doubtful: the trained weights' map was below policy.confident, so the pair adapts
    doubtful_scope for policy.doubtful_steps steps, whatever its first loss and without the
    plateau test."""
    tuned = copy.deepcopy(model).train()
    gen = torch.Generator().manual_seed(seed)
    sample, lr = policy.sample, policy.lr
    # a doubtful map adapts its scope from the first step (as --tta N does); else the first
    # step's loss, of the last layer, picks the scope of the rest
    stage = TTAStage(tuned, ops_a, ops_b, policy.doubtful_scope if doubtful else "last", sample, lr, gen, partial_a)
    losses = [stage.step()]
    scope, budget = policy.near_scope, policy.max_steps
    if doubtful:
        scope, budget = policy.doubtful_scope, policy.doubtful_steps
    elif losses[0] > policy.far_loss:  # far from training: adapt the last block too, from here on
        scope, budget = policy.far_scope, policy.far_max_steps
    if scope != "last" and not doubtful:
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
