"""Save / load / validate checkpoints: a plain state dict plus a JSON-able config.

Loaded with torch.load(weights_only=True): no pickled code ever runs.
"""
from __future__ import annotations

import json
import os
import warnings

import torch

from .. import __version__
from ..errors import CheckpointError
from .model import FMatchModel

CHECKPOINT_FORMAT = 1
SHIPPED_DIR = os.path.join(os.path.dirname(os.path.dirname(__file__)), "models")  # fmatch_cli/models
SHIPPED = {"faust": "faust.pt", "smal": "smal.pt", "faust_partial": "faust_partial.pt",
           "smal_partial": "smal_partial.pt"}
PARTIAL_MODELS = ("faust_partial", "smal_partial")  # for a partial A (Matcher, docs/partial.md)


def atomic_torch_save(obj, path: str) -> None:
    from ..io.map_files import atomic_output

    with atomic_output(path, ".pt") as tmp:
        torch.save(obj, tmp)


def save_checkpoint(path, model: FMatchModel, k: int, extra: dict | None = None, train_state: dict | None = None):
    """model weights + config (+ optimiser/scheduler/RNG state for --resume)."""
    config = dict(format=CHECKPOINT_FORMAT, fmatch_version=__version__, torch_version=torch.__version__,
                  model=model.config, k=k, learned=model.learned(), **(extra or {}))
    obj = {"fmatch_checkpoint": CHECKPOINT_FORMAT, "config_json": json.dumps(config),
           "model": model.state_dict()}
    if train_state is not None:
        obj["train_state"] = train_state
    atomic_torch_save(obj, path)


def installed_models() -> list:
    """Names of the shipped models whose weights are installed, in SHIPPED's order."""
    return [n for n, f in SHIPPED.items() if os.path.exists(os.path.join(SHIPPED_DIR, f))]


def resolve_model(name_or_path: str | None) -> str:
    """A shipped model name (SHIPPED) or a file path -> a file path."""
    name = name_or_path or "faust"
    if name in SHIPPED:
        path = os.path.join(SHIPPED_DIR, SHIPPED[name])
        if not os.path.exists(path):
            raise CheckpointError(f"shipped model '{name}' is not installed ({path} missing)")
        return path
    return name


def read_checkpoint(path: str) -> dict:
    if not os.path.isfile(path):
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        with warnings.catch_warnings():  # a damaged file can make torch warn of its pickle protocol
            warnings.simplefilter("ignore", UserWarning)
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types on garbage
        raise CheckpointError(f"{path}: not a readable fmatch checkpoint ({type(exc).__name__})") from None
    if not isinstance(obj, dict) or "fmatch_checkpoint" not in obj:
        raise CheckpointError(f"{path}: not an fmatch checkpoint")
    fmt = obj["fmatch_checkpoint"]
    if type(fmt) is not int or fmt != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: checkpoint format {' '.join(str(fmt).split())[:40]} is not supported "
                              f"(this fmatch {__version__} reads format {CHECKPOINT_FORMAT})")
    try:
        obj["config"] = json.loads(obj["config_json"])
    except (KeyError, TypeError, ValueError):
        raise CheckpointError(f"{path}: checkpoint config is missing or corrupt") from None
    return obj


def load_model(name_or_path: str | None, device="cpu") -> tuple[FMatchModel, dict]:
    """Load a model for inference; returns (model in eval mode, config)."""
    path = resolve_model(name_or_path)
    obj = read_checkpoint(path)
    cfg = obj["config"]
    try:
        int(cfg["k"])  # the matcher needs it
        model = FMatchModel(**cfg["model"])
        model.load_state_dict(obj["model"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        msg = " ".join(str(exc).split()) or type(exc).__name__  # all lines: torch's first one says little
        msg = f"missing {exc}" if isinstance(exc, KeyError) else msg[:160]
        raise CheckpointError(f"{path}: checkpoint does not fit the model ({msg})") from None
    return model.to(device).eval(), cfg


def export_model(src: str, dst: str) -> dict:
    """Copy a training checkpoint without its optimiser / RNG state (what ships in the package)."""
    obj = read_checkpoint(src)
    out = {k: obj[k] for k in ("fmatch_checkpoint", "config_json", "model")}
    atomic_torch_save(out, dst)
    return obj["config"]


if __name__ == "__main__":  # python -m fmatch_cli.nn.checkpoint export SRC DST
    import sys

    if len(sys.argv) != 4 or sys.argv[1] != "export":
        sys.exit("usage: python -m fmatch_cli.nn.checkpoint export SRC.pt DST.pt")
    cfg = export_model(sys.argv[2], sys.argv[3])
    print(json.dumps(cfg["learned"]), cfg.get("train", {}).get("steps"))
