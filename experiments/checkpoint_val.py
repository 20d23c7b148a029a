"""Each checkpoint's error on validation pairs of training shapes, per pair and per pairs file:
the map `fmatch match --model CHECKPOINT --tta 0` writes (the default refinement, no adaptation).

    FMATCH_DATA=... python experiments/checkpoint_val.py --folder runs/faust_rm \
        --pairs runs/val_train.txt runs/faust_rm/val_remade.txt \
        --checkpoint stage5=src/fmatch_cli/models/faust.pt --checkpoint h5=runs/faust_h5.pt [--out FILE]

FOLDER holds off/NAME.off and corres/NAME.vts for every name of the pairs files (bench/remade_val.py
writes one: links to the FAUST_r training shapes and the remade ones). Rows go to
experiments/results/checkpoint_val.json under "LABEL PAIRS-FILE-STEM" (kept across runs).

A PATH of the form A.pt+B.pt is an ensemble: the map uses both checkpoints' features, each
normalised per vertex and joined (so that a feature similarity is the mean of the two models'
cosines), in every search A.pt's features would have been used in.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [os.path.join(HERE, "..", "src"), os.path.join(HERE, "..", "bench")]

from accuracy import _write_json, git_commit, run  # noqa: E402
from fmatch_cli.matching import Matcher  # noqa: E402
from fmatch_cli.nn.checkpoint import load_model  # noqa: E402
from fmatch_cli.train.trainer import validation_pairs  # noqa: E402


def ensemble(matcher, models) -> None:
    """Make matcher's model give its features joined with those of `models` (each normalised)."""
    import torch

    model = next(iter(matcher.models.values()))
    own = model.features

    def features(ops, augment=False):
        unit = torch.nn.functional.normalize
        return torch.cat([unit(own(ops, augment), dim=-1)] + [unit(m.features(ops, augment), dim=-1) for m in models],
                         1) / len(models + [model]) ** 0.5

    model.features = features


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--folder", required=True)
    ap.add_argument("--pairs", nargs="+", required=True)
    ap.add_argument("--checkpoint", action="append", required=True, metavar="LABEL=PATH")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "checkpoint_val.json"))
    ap.add_argument("--cache-dir", default=None)
    args = ap.parse_args()
    results = json.load(open(args.out)) if os.path.exists(args.out) else {}
    for item in args.checkpoint:
        label, path = item.split("=", 1)
        path, *others = path.split("+")
        matcher = Matcher(model=path, tta=0, cache_dir=args.cache_dir)
        if others:
            ensemble(matcher, [load_model(p)[0] for p in others])
        for pf in args.pairs:
            key = f"{label} {os.path.splitext(os.path.basename(pf))[0]}"
            row = run(matcher, validation_pairs(args.folder, pf), key, progress=False)
            results[key] = dict(checkpoint=os.path.basename(path), pairs_file=os.path.basename(pf), error=row["error"],
                                per_pair=[round(e, 4) for e in row["per_pair"]], confidence=row["confidence"],
                                median_seconds=row["median_seconds"], commit=git_commit())
            print(f"{key}: {row['error']:.3f} ({row['pairs']} pairs; worst {max(row['per_pair']):.2f})", flush=True)
            _write_json(args.out, results)


if __name__ == "__main__":
    main()
