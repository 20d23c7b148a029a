"""The cached spectral stage for many files: `fmatch preprocess`, and shape loading."""
from __future__ import annotations

import time
import warnings
from concurrent.futures import ProcessPoolExecutor

from .cache import SpectralCache
from .errors import FmatchError
from .mesh import Mesh, load_mesh
from .spectral import SpectralShape


def load_shape(path, k: int = 200, cache_dir: str | None = None) -> tuple[Mesh, SpectralShape, bool]:
    """Read, validate and preprocess one mesh; returns (mesh, spectral, cache_hit)."""
    mesh = load_mesh(path, min_vertices=k + 1)
    for w in mesh.warnings:
        warnings.warn(f"{path}: {w}")
    cache = SpectralCache(cache_dir)
    shape = cache.get(mesh, k)
    return mesh, shape, cache.last_hit


def _one(args):
    path, k, cache_dir = args
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            mesh, shape, hit = load_shape(path, k, cache_dir)
        return dict(path=path, vertices=mesh.n_vertices, faces=int(mesh.faces.shape[0]),
                    seconds=time.perf_counter() - t0, hit=hit, error=None,
                    warnings=[str(w.message) for w in caught])
    except FmatchError as exc:
        return dict(path=path, error=str(exc), seconds=time.perf_counter() - t0, warnings=[])


def preprocess_files(paths, k=200, cache_dir=None, jobs=1, on_done=None) -> list[dict]:
    """Preprocess each file into the cache; one result row per file, in input order.

    A file that fails gives a row with ``error`` set; the others still run.
    ``on_done(row)`` is called as each file finishes (for progress bars).
    """
    tasks = [(p, k, cache_dir) for p in paths]
    rows = {}
    if jobs <= 1 or len(tasks) <= 1:
        for t in tasks:
            rows[t[0]] = r = _one(t)
            if on_done:
                on_done(r)
    else:
        with ProcessPoolExecutor(max_workers=jobs) as ex:
            for r in ex.map(_one, tasks):
                rows[r["path"]] = r
                if on_done:
                    on_done(r)
    return [rows[p] for p in paths]
