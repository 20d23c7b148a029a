"""TTA on validation pairs of training shapes: the loss of every step and the error at chosen
steps, per pair, for each scope; the data the adaptive rule's thresholds are chosen from.

    python experiments/validate_tta.py [--data DIR] [--groups faust_train:faust,smal_train:faust,smal_train:smal]
        [--scopes last,head] [--steps 60] [--eval-at 0,5,10,20,30,45,60]

A group is PAIRS:MODEL: bench/val_pairs/PAIRS.txt (its dataset from the name's prefix) matched
with MODEL, a shipped model's name or a checkpoint file. A scope is last, head or all, with an
optional learning rate (all@3e-4; default 1e-3). For each pair and scope the model is adapted for
--steps steps from the trained weights; at each --eval-at step the map is made with the default
refinement and its mean geodesic error (x100) recorded. --part I/N takes every N-th pair (one
process each, each with its own --out); --summary A.json B.json ... prints the replayed rule
on their curves put together. Writes experiments/results/tta_validation.json (curves, and a summary of
the adaptive rule replayed on them) and prints the summary (docs/tta.md quotes it).
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import sys
import time
import warnings

HERE = os.path.dirname(os.path.abspath(__file__))
BENCH = os.path.join(HERE, "..", "bench")  # bench/accuracy.py's helpers, bench/val_pairs
sys.path.insert(0, os.path.join(HERE, "..", "src"))
sys.path.insert(0, BENCH)
sys.path.insert(0, HERE)

from accuracy import _orig_verts, ground_truth, val_pairs  # noqa: E402

from fmatch_cli.evaluate import GeodesicDistances, geodesic_errors  # noqa: E402
from fmatch_cli.fmaps.maps import to_original  # noqa: E402
from fmatch_cli.matching import (Matcher, TTAPolicy, TTAStage, coord_weight_for, map_confidence, network_p2p,  # noqa: E402
                              shard)
from fmatch_cli.io.mesh import load_mesh  # noqa: E402


def start(args) -> dict:
    """Checks --data (exits when absent), one torch thread, warnings off; the results so far in --out."""
    if not os.path.isdir(args.data):
        sys.exit(f"benchmark data not found at {args.data}: set FMATCH_DATA or --data")
    import torch

    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    if not os.path.exists(args.out):
        return {}
    with open(args.out) as fh:
        return json.load(fh)


def save(path, results):
    """Write results as JSON, atomically."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + ".tmp", "w") as fh:
        json.dump(results, fh, indent=1)
    os.replace(path + ".tmp", path)


def pair_curve(matcher, a, b, ga, gb, scope, steps, eval_at, geo, lr=1e-3):
    """{'loss': [per step], 'error': {step: error x100}, 'confidence': {step: the map's confidence
    and residuals (match.map_confidence)}, 'step_seconds': mean}."""
    import torch

    from fmatch_cli.matching.model_choice import choose_model

    mesh_a, shape_a, ops_a, _ = matcher._shape(a)
    mesh_b, shape_b, ops_b, _ = matcher._shape(b)
    name, _, ops_a, ops_b, _ = choose_model(matcher.models, ops_a, ops_b)  # a canonical-pose model's frames
    gta, gtb = ground_truth(load_mesh(a), b, ga, gb)
    coord = coord_weight_for(matcher.models[name], matcher.coord_weight)  # as Matcher.match (full pairs)
    tuned = copy.deepcopy(matcher.models[name]).train()
    stage = TTAStage(tuned, ops_a, ops_b, scope, matcher.sample, lr, torch.Generator().manual_seed(0))
    losses, errors, confs, spent = [], {}, {}, 0.0
    for t in range(steps + 1):
        if t in eval_at:
            with torch.no_grad():
                F_a, F_b = stage.features()
                p2p, _, p2p_ba = network_p2p(F_a, F_b, ops_a, ops_b, mesh_b.faces, faces_a=mesh_a.faces,
                                             coord_weight=coord)
            p2p = p2p.cpu().numpy()
            confs[t] = map_confidence(shape_a, shape_b, p2p, None if p2p_ba is None else p2p_ba.cpu().numpy())
            p2p = to_original(p2p, mesh_a, mesh_b)
            errors[t] = float(geodesic_errors(None, None, p2p, gta, gtb, geo=geo).mean() * 100)
        if t < steps:
            t0 = time.perf_counter()
            losses.append(stage.step())
            spent += time.perf_counter() - t0
    return dict(loss=losses, error=errors, confidence=confs, step_seconds=spent / max(steps, 1))


def replay(curves_by_scope, policy):
    """The adaptive rule replayed on recorded curves: [(steps, scope, error at the last evaluated
    step not after the stop)] per pair. With policy.confident, a pair whose step-0 map is at
    least that confident keeps it (0 steps) and any other follows the curve of
    policy.far_scope; without it (or on curves recorded without confidence), a pair whose first
    loss is above policy.far_loss does (recorded from the trained weights; the rule's one step
    of scope "last" before it is left out)."""
    from fmatch_cli.matching import loss_plateau

    out = []
    near = curves_by_scope[policy.near_scope]["curves"]
    far = curves_by_scope.get(policy.far_scope, {}).get("curves")
    for i, c in enumerate(near):
        scope, budget = policy.near_scope, policy.max_steps
        if policy.confident is not None and _has(c.get("confidence", {}), 0):
            if _at(c["confidence"], 0)["confidence"] >= policy.confident:
                out.append((0, None, _at(c["error"], 0)))
                continue
            if far is not None:  # a fixed number of steps, no plateau test
                c = far[i]
                t = max(int(t) for t in c["error"] if int(t) <= policy.doubtful_steps)
                out.append((t, policy.far_scope, _at(c["error"], t)))
                continue
        elif c["loss"][0] > policy.far_loss and far is not None:
            scope, budget, c = policy.far_scope, policy.far_max_steps, far[i]
        losses = c["loss"][:1]
        while len(losses) < min(budget, len(c["loss"])) and not loss_plateau(losses, policy.window, policy.min_drop):
            losses.append(c["loss"][len(losses)])
        evaluated = sorted(int(t) for t in c["error"] if int(t) <= len(losses))
        out.append((len(losses), scope, _at(c["error"], evaluated[-1])))
    return out


def _has(by_step, t):
    return str(t) in by_step or t in by_step


def _at(by_step, t):
    """by_step[t]: steps are int keys in a run's results, str keys once read back from JSON."""
    return by_step[str(t)] if str(t) in by_step else by_step[t]


POLICIES = {"auto (default)": TTAPolicy(), "auto without the confidence test": TTAPolicy(confident=None)}


def merged(paths) -> dict:
    """The curves of several result files (parts of one run), group by group and scope by scope."""
    out = {}
    for path in paths:
        with open(path) as fh:
            for group, by_scope in json.load(fh).items():
                for scope, rec in by_scope.items():
                    mine = out.setdefault(group, {}).setdefault(scope, dict(steps=rec["steps"], curves=[]))
                    mine["curves"] += rec["curves"]
    return out


def summary(results, policies):
    """Printed: each scope's mean error at each recorded step, and each policy's mean error and
    steps, on each group."""
    for group, by_scope in results.items():
        for scope, rec in by_scope.items():
            curves = rec["curves"]
            steps = sorted({int(t) for c in curves for t in c["error"]})
            errs = "  ".join(f"{t}:{statistics.mean(_at(c['error'], t) for c in curves):.2f}" for t in steps)
            print(f"{group:18s} {scope:10s} {len(curves)} pairs  {errs}  "
                  f"({statistics.mean(c['step_seconds'] for c in curves):.2f} s/step)", flush=True)
        for name, policy in policies.items():
            if policy.near_scope not in by_scope:
                continue
            rows = replay(by_scope, policy)
            print(f"{group:18s} {name:40s} error {statistics.mean(r[2] for r in rows):6.2f}  "
                  f"steps {statistics.mean(r[0] for r in rows):5.1f}  "
                  f"scopes {','.join(sorted(set(str(r[1]) for r in rows)))}", flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--groups", default="faust_train:faust,smal_train:faust,smal_train:smal")
    ap.add_argument("--scopes", default="last,head")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--eval-at", default="0,5,10,20,30,45,60")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "tta_validation.json"))
    ap.add_argument("--part", default=None, help="I/N: every N-th pair, from the I-th")
    ap.add_argument("--summary", nargs="+", default=None, help="JSON files to replay the rule on, together")
    args = ap.parse_args()
    if args.summary:
        summary(merged(args.summary), POLICIES)
        return
    results = start(args)
    eval_at = {int(x) for x in args.eval_at.split(",")}
    matchers, geo = {}, {}
    for scope_lr in args.scopes.split(","):  # every group with the cheap scope first
        scope, _, lr = scope_lr.partition("@")
        for group in args.groups.split(","):
            pairs_name, model = group.split(":")
            if model not in matchers:
                matchers[model] = Matcher(model, tta=0)
            pairs = shard(val_pairs(args.data, os.path.join(BENCH, "val_pairs", pairs_name + ".txt")), args.part)
            curves = []
            for n, (a, b, ga, gb) in enumerate(pairs):
                if b not in geo:
                    mb = load_mesh(b)
                    geo[b] = GeodesicDistances(_orig_verts(mb), mb.kept[mb.faces])
                c = pair_curve(matchers[model], a, b, ga, gb, scope, args.steps, eval_at, geo[b], float(lr or 1e-3))
                c["pair"] = [os.path.basename(a), os.path.basename(b)]
                curves.append(c)
                errs = " ".join(f"{t}:{e:.2f}" for t, e in sorted(c["error"].items()))
                print(f"  [{group} {scope_lr}] {n + 1}/{len(pairs)} loss {c['loss'][0]:.1f} -> {c['loss'][-1]:.1f}; "
                      f"{errs} ({c['step_seconds']:.2f} s/step)", flush=True)
            results.setdefault(group, {})[scope_lr] = dict(steps=args.steps, curves=curves)
            for t in sorted(eval_at):
                print(f"{group} {scope_lr} step {t}: mean error "
                      f"{statistics.mean(c['error'][t] for c in curves):.2f}", flush=True)
            save(args.out, results)
    summary(results, POLICIES)

if __name__ == "__main__":
    main()
