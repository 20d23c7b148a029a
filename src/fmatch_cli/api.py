"""The Python API: match two shapes given as paths, trimesh meshes or arrays.

    import fmatch_cli
    res = fmatch_cli.match("a.off", "b.off")
    res.p2p_ab          # (n_a,) for each vertex of A its vertex of B
    res.confidence, res.info, res.seconds

    matcher = fmatch_cli.Matcher(settings=fmatch_cli.Settings().replace(**{"refine.start": 20}))
    for a, b in pairs:
        res = matcher.match(a, b)    # the models are loaded once

A shape is a mesh file path, a trimesh.Trimesh (or anything with .vertices and .faces), a
(vertices (n, 3), faces (m, 3)) pair, or vertices (n, 3) alone (a point cloud). It is checked
as a file is (mesh.validate): bad input raises errors.InputError with a one-line message.
"""
from __future__ import annotations

from .matching.pipeline import Matcher as _PipelineMatcher
from .matching.pipeline import MatchResult
from .nn.checkpoint import load_model as _load_model
from .settings import Settings

__all__ = ["Matcher", "MatchResult", "Settings", "load_model", "match"]


class Matcher(_PipelineMatcher):
    """matching.pipeline.Matcher with the API's defaults: model "auto", method "network", TTA
    "auto", the device "auto" (CUDA where available), settings Settings()."""

    def __init__(self, model: str | None = "auto", method: str = "network", tta: int | str | None = "auto",
                 device: str = "auto", cache_dir: str | None = None, settings: Settings | None = None,
                 k: int | None = None):
        from .train.trainer import select_device

        super().__init__(model=model if method == "network" else None, method=method,
                         tta=tta if method == "network" else None, device=str(select_device(device)),
                         cache_dir=cache_dir, k=k, settings=settings)


def match(a, b, model: str | None = "auto", method: str = "network", tta: int | str | None = "auto",
          settings: Settings | None = None, both: bool = False, partial: bool | None = None,
          coverage: bool | None = None, device: str = "auto", cache_dir: str | None = None) -> MatchResult:
    """Match shape a to shape b (module docstring): a MatchResult with p2p_ab, p2p_ba (with
    both), C_ba, confidence, coverage (for a partial A, or with coverage=True) and info.
    partial: A is a part of B [default: detected]. cache_dir: the spectral cache [default: none;
    fmatch_cli.spectral.cache.default_cache_dir() is the CLI's]. For many pairs keep one Matcher."""
    return Matcher(model, method, tta, device, cache_dir, settings).match(a, b, both=both, partial=partial,
                                                                       coverage=coverage)


def load_model(name_or_path: str = "faust", device: str = "cpu"):
    """(model, config) of a shipped model name (faust, smal, faust_partial, smal_partial) or a
    checkpoint file, in eval mode; errors.CheckpointError for a file of another version."""
    return _load_model(name_or_path, device)
