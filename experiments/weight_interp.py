"""Checkpoints on the straight line between two of one model's training stages (weight
interpolation, as in WiSE-FT: Wortsman et al., CVPR 2022), for experiments/checkpoint_val.py.

    python experiments/weight_interp.py A.pt B.pt --alpha 0.25 0.5 0.75 --out runs/interp

writes OUT/interp_<alpha>.pt = (1 - alpha) A + alpha B for every floating tensor of the state
dict (the solver's log-lambda and gamma logit included), with B's config, its `learned` values
recomputed from the interpolated model and `train.interpolated` = {a, b, alpha}. Both
checkpoints must have the same architecture (one stage fine-tuned from the other's line).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "src"))

from fmatch_cli.nn.checkpoint import atomic_torch_save, load_model, read_checkpoint  # noqa: E402


def interpolate(path_a: str, path_b: str, alpha: float, out: str) -> dict:
    """Write (1 - alpha) A + alpha B to `out`; returns its config."""
    a, b = read_checkpoint(path_a), read_checkpoint(path_b)
    if set(a["model"]) != set(b["model"]) or any(a["model"][k].shape != v.shape for k, v in b["model"].items()):
        raise SystemExit("the two checkpoints have different architectures")
    state = {k: (1 - alpha) * a["model"][k] + alpha * v if v.is_floating_point() else v
             for k, v in b["model"].items()}
    config = dict(b["config"])
    config["train"] = dict(config.get("train", {}), interpolated=dict(
        a=os.path.basename(path_a), b=os.path.basename(path_b), alpha=alpha))
    obj = {"fmatch_checkpoint": b["fmatch_checkpoint"], "config_json": json.dumps(config), "model": state}
    atomic_torch_save(obj, out)
    model, _ = load_model(out)
    config["learned"] = model.learned()
    obj["config_json"] = json.dumps(config)
    atomic_torch_save(obj, out)
    return config


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--alpha", type=float, nargs="+", required=True)
    ap.add_argument("--out", required=True, help="folder of the interpolated checkpoints")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    for alpha in args.alpha:
        path = os.path.join(args.out, f"interp_{alpha:g}.pt")
        cfg = interpolate(args.a, args.b, alpha, path)
        print(path, json.dumps(cfg["learned"]))


if __name__ == "__main__":
    main()
