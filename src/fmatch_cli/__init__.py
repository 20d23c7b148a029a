"""fmatch: dense non-rigid 3D shape matching.

Map convention used everywhere: ``p2p_ab`` is an integer array with one entry per
vertex of A giving its matched vertex on B ("A -> B"). ``C_ba`` is the k x k
functional map that transports spectral coefficients of functions on B to A.

Python API (docs/python.md)::

    import fmatch_cli
    res = fmatch_cli.match("a.off", "b.off")     # paths, trimesh.Trimesh, (V, F) or V alone
    res.p2p_ab, res.confidence
    m = fmatch_cli.Matcher()                     # models loaded once, for many pairs
"""
import os

# Multi-threaded OpenBLAS makes scipy's eigsh erratic (1 s to 20 s) on small
# machines; one thread is fast and stable. Must be set before numpy loads.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

__version__ = "0.5.0"

__all__ = ["Matcher", "MatchResult", "Settings", "load_model", "match", "__version__"]


def __getattr__(name):
    """The API's names, imported on first use (the CLI's start-up does not load torch)."""
    import importlib

    if name in ("Matcher", "MatchResult", "Settings", "load_model", "match"):
        return getattr(importlib.import_module(".api", __name__), name)
    try:
        return importlib.import_module(f".{name}", __name__)  # a submodule: fmatch_cli.spectral.cache, ...
    except ModuleNotFoundError:
        raise AttributeError(f"module 'fmatch_cli' has no attribute '{name}'") from None
