"""The cached spectral stage for many files: `fmatch preprocess`, and shape loading."""
from __future__ import annotations

import os
import time
import traceback
import warnings

from ..errors import FmatchError, InputError
from ..geometry.orientation import outward
from ..io.mesh import Mesh, load_mesh, validate
from ..settings import DEFAULTS
from .cache import SpectralCache
from .shape import SpectralShape


def read_input(source, name: str | None = None) -> Mesh:
    """A validated Mesh of a mesh file path, a trimesh.Trimesh (anything with .vertices and
    .faces), a (vertices (n, 3), faces (m, 3)) pair or vertices (n, 3) alone (a point cloud).
    name: how messages call an in-memory shape [default: 'mesh']."""
    import numpy as np

    if isinstance(source, (str, os.PathLike)):
        return load_mesh(source)
    label = name or "mesh"
    if hasattr(source, "vertices") and hasattr(source, "faces"):
        verts, faces = source.vertices, source.faces
    elif isinstance(source, (tuple, list)) and len(source) == 2:
        verts, faces = source
    else:
        verts, faces = source, np.zeros((0, 3), dtype=np.int64)
    try:
        verts = np.asarray(verts, dtype=np.float64)
        faces = np.zeros((0, 3), dtype=np.int64) if faces is None else np.asarray(faces)
    except (TypeError, ValueError):
        raise InputError(f"{label}: expected a path, a trimesh.Trimesh, (vertices, faces) or vertices (n, 3)") from None
    if faces.size and (faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer)):
        raise InputError(f"{label}: faces must be an (m, 3) array of vertex indices (triangles)")
    return validate(label, verts, faces)


def prepare_mesh(source, k: int = 200, name: str | None = None,
                 inward: float = DEFAULTS.partial.inward_volume, min_boundary: float = DEFAULTS.partial.min_boundary
                 ) -> Mesh:
    """The mesh of `load_shape` before its spectral stage: read, validated, a whole one wound
    outward; its repair warnings issued. InputError when it has no more than k usable vertices."""
    mesh = outward(read_input(source, name), inward, min_boundary)
    if mesh.n_vertices <= k:
        raise InputError(f"{mesh.path}: mesh has {mesh.n_vertices} usable vertices; at least {k + 1} "
                         f"are needed for k={k} eigenfunctions (use a smaller --k)")
    for w in mesh.warnings:
        warnings.warn(f"{mesh.path}: {w}")
    return mesh


def load_shape(source, k: int = 200, cache_dir: str | None = None, name: str | None = None,
               inward: float = DEFAULTS.partial.inward_volume, min_boundary: float = DEFAULTS.partial.min_boundary
               ) -> tuple[Mesh, SpectralShape, bool]:
    """Read, validate and preprocess one shape (read_input: a path or an in-memory mesh), a
    whole one wound outward (geometry.orientation.outward); returns (mesh, spectral, cache_hit).

    The mesh's repair warnings are issued with `warnings.warn` (prefixed by the path).
    InputError when the input is bad or has no more than k usable vertices.
    """
    mesh = prepare_mesh(source, k, name, inward, min_boundary)
    cache = SpectralCache(cache_dir)
    shape = cache.get(mesh, k)
    return mesh, shape, cache.last_hit


def _one(args):
    path, k, cache_dir = args
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            mesh = prepare_mesh(path, k)
            hit = SpectralCache(cache_dir).ensure(mesh, k)
        except FmatchError as exc:
            return dict(path=path, error=str(exc), code=exc.exit_code,
                        seconds=time.perf_counter() - t0, warnings=[str(w.message) for w in caught])
        except MemoryError:
            return dict(path=path, error=f"{path}: out of memory", code=1,
                        seconds=time.perf_counter() - t0, warnings=[str(w.message) for w in caught])
        except Exception as exc:  # a bug: report it on this file, go on with the others
            last = traceback.extract_tb(exc.__traceback__)[-1]
            return dict(path=path, code=1, seconds=time.perf_counter() - t0,
                        error=f"{path}: internal error ({type(exc).__name__}: {str(exc)[:100]} "
                              f"at {last.name}:{last.lineno})",
                        warnings=[str(w.message) for w in caught])
    return dict(path=path, vertices=mesh.n_vertices, faces=int(mesh.faces.shape[0]),
                seconds=time.perf_counter() - t0, hit=hit, error=None, code=0,
                warnings=[str(w.message) for w in caught])


def preprocess_files(paths, k=200, cache_dir=None, jobs=1, on_done=None) -> list[dict]:
    """Preprocess each file into the cache; one result row per file, in input order.

    A row has path, seconds, warnings, error (None or the one-line message) and code
    (0, or the exit code the error maps to); successful rows also vertices, faces, hit.
    A file that fails gives a row with ``error`` set; the others still run.
    ``on_done(row)`` is called as each file finishes (for progress bars). With
    jobs > 1 the files run in that many worker processes (spawned, so safe alongside
    threads such as a progress bar's).
    """
    tasks = [(p, k, cache_dir) for p in paths]
    rows = [None] * len(tasks)
    if jobs <= 1 or len(tasks) <= 1:
        for i, t in enumerate(tasks):
            rows[i] = r = _one(t)
            if on_done:
                on_done(r)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(jobs, len(tasks)), mp_context=ctx) as ex:
            futures = {ex.submit(_one, t): i for i, t in enumerate(tasks)}
            for fut in as_completed(futures):
                i = futures[fut]
                try:
                    r = fut.result()
                except Exception as exc:  # a worker died (killed, out of memory)
                    r = dict(path=tasks[i][0], error=f"{tasks[i][0]}: worker failed ({type(exc).__name__})",
                             code=1, seconds=0.0, warnings=[])
                rows[i] = r
                if on_done:
                    on_done(r)
    return rows
