"""Content-addressed cache of `SpectralShape` (atomic writes, versioned, corruption-safe).

Key: sha256 of the cleaned vertex and face bytes, the Laplacian type and
FORMAT_VERSION; never the file name, nor k: an entry holds the eigenpairs of the
largest k computed so far, a request for fewer slices it, one for more recomputes
and replaces it. Entries are uncompressed .npz files written to a temporary file
in the same folder and renamed over the old one (atomic, so concurrent writers and
readers never see a partial file), loaded with allow_pickle=False. An entry that
cannot be read back (truncated, garbage, other version, inconsistent arrays) is
reported once per process with a warning and recomputed.
"""
from __future__ import annotations

import hashlib
import os
import warnings as _warnings

import numpy as np

from ..errors import InputError
from ..io.mesh import Mesh
from .shape import N_WKS, SpectralShape

FORMAT_VERSION = 2
_WARNED: set = set()
_DENSE = ("vertices", "faces", "mass", "evals", "evecs", "wks", "centre")
_SPARSE = ("grad_x", "grad_y", "stiffness")


def default_cache_dir() -> str:
    env = os.environ.get("FMATCH_CACHE")
    if env:
        return env
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "fmatch")


def mesh_key(mesh: Mesh) -> str:
    """Hash of the geometry and the options that change the result (not of k)."""
    h = hashlib.sha256()
    h.update(f"fmatch-spectral-v{FORMAT_VERSION};robust={mesh.needs_robust_laplacian};".encode())
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(b"|")
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()[:40]


def save_npz_atomic(path: str, arrays: dict) -> None:
    """Write arrays to `path` through a temporary file in the same folder and rename
    (an unwritable location raises InputError, like every output)."""
    from ..io.map_files import atomic_output

    with atomic_output(path, ".npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def _pack(s: SpectralShape) -> dict:
    out = {name: np.asarray(getattr(s, name)) for name in _DENSE}
    out["scale"] = np.array(s.scale)
    out["format_version"] = np.array(FORMAT_VERSION)
    for name in _SPARSE:
        m = getattr(s, name).tocsr()
        out[name + "_data"], out[name + "_indices"], out[name + "_indptr"] = m.data, m.indices, m.indptr
    return out


def _check(z) -> dict:
    """The dense arrays of an entry, checked for consistency (ValueError otherwise), and the
    raw parts of its sparse operators; builds no scipy object."""
    if not hasattr(z, "files"):
        raise ValueError("not an npz archive")
    if int(z["format_version"]) != FORMAT_VERSION:
        raise ValueError("other format version")
    kw = {name: z[name] for name in _DENSE}
    n, k = kw["vertices"].shape[0], kw["evals"].shape[0]
    if (kw["vertices"].shape != (n, 3) or kw["evecs"].shape != (n, k) or kw["evals"].shape != (k,)
            or kw["mass"].shape != (n,) or kw["wks"].shape != (n, N_WKS) or kw["faces"].ndim != 2
            or kw["centre"].shape != (3,)):
        raise ValueError("inconsistent shapes")
    faces = kw["faces"]
    if faces.size and (faces.min() < 0 or faces.max() >= n):
        raise ValueError("face indices out of range")
    if not (np.isfinite(kw["evecs"]).all() and np.isfinite(kw["evals"]).all() and np.isfinite(kw["mass"]).all()
            and np.isfinite(kw["wks"]).all()):
        raise ValueError("non-finite values")
    for name in _SPARSE:
        data, indices, indptr = (z[name + suffix] for suffix in ("_data", "_indices", "_indptr"))
        if (indptr.shape != (n + 1,) or data.shape != indices.shape or data.ndim != 1 or indptr[0] != 0
                or indptr[-1] != len(indices) or (np.diff(indptr) < 0).any()
                or (indices.size and (indices.min() < 0 or indices.max() >= n))):
            raise ValueError("inconsistent sparse operator")
        kw[name] = (data, indices, indptr)
    kw["scale"] = float(z["scale"])
    return kw


def _unpack(kw: dict) -> SpectralShape:
    import scipy.sparse as sp

    n = kw["vertices"].shape[0]
    sparse = {name: sp.csr_matrix(kw[name], shape=(n, n)) for name in _SPARSE}
    return SpectralShape(**{**kw, **sparse})


class SpectralCache:
    """get(mesh, k) returns the cached SpectralShape, computing and storing it on a miss.

    An entry holds at least k eigenpairs; a request for fewer slices it, one for
    more recomputes. ``cache_dir=None`` disables storage.
    """

    def __init__(self, cache_dir: str | None = None):
        self.cache_dir = cache_dir
        self.last_hit = False

    def path_for(self, mesh: Mesh) -> str:
        return os.path.join(self.cache_dir, mesh_key(mesh) + ".npz")

    def _read(self, path: str, k: int, mesh: Mesh | None):
        """The checked arrays of the entry at `path` (see `_check`), or None: missing, too few
        eigenpairs, or unreadable (then warned once and left to be overwritten)."""
        if not os.path.exists(path):
            return None
        try:
            with open(path, "rb") as fh:  # our handle: np.load leaks its own on errors
                z = np.load(fh, allow_pickle=False)
                try:
                    kw = _check(z)
                finally:
                    if hasattr(z, "close"):
                        z.close()
            if mesh is not None and (kw["vertices"].shape[0] != mesh.n_vertices
                                     or kw["faces"].shape != mesh.faces.shape):
                raise ValueError("entry does not match the mesh")
        except FileNotFoundError:  # removed since the check: a plain miss
            return None
        except Exception as exc:  # any unreadable entry: zip, npy, pickle or shape errors
            if path not in _WARNED:
                _WARNED.add(path)
                _warnings.warn(f"cache entry {path} is corrupt ({type(exc).__name__}: "
                               f"{str(exc).splitlines()[0][:60] if str(exc) else ''}); recomputing")
            return None
        return kw if kw["evals"].shape[0] >= k else None

    def load(self, path: str, k: int, mesh: Mesh | None = None):
        """The entry at `path` sliced to k eigenpairs, or None (missing, too few
        eigenpairs, or unreadable: then warned once and left to be overwritten)."""
        kw = self._read(path, k, mesh)
        return None if kw is None else truncate(_unpack(kw), k)

    def get(self, mesh: Mesh, k: int = 200) -> SpectralShape:
        self.last_hit = False
        if self.cache_dir is None:
            return compute_spectral(mesh, k)
        path = self.path_for(mesh)
        s = self.load(path, k, mesh)
        if s is not None:
            self.last_hit = True
            return s
        s = compute_spectral(mesh, k)
        self._store(path, s)
        return s

    def ensure(self, mesh: Mesh, k: int = 200) -> bool:
        """Make sure the cache holds a readable entry of at least k eigenpairs for `mesh`,
        computing and storing it otherwise; True on a hit. Reads a hit's arrays without
        building the shape (`fmatch preprocess`). Without a cache folder: computes, False."""
        if self.cache_dir is None:
            compute_spectral(mesh, k)
            return False
        path = self.path_for(mesh)
        if self._read(path, k, mesh) is not None:
            return True
        self._store(path, compute_spectral(mesh, k))
        return False

    def _store(self, path: str, s: SpectralShape) -> None:
        try:
            save_npz_atomic(path, _pack(s))
        except InputError as exc:  # an unwritable cache is not the user's input: warn, go on
            _warnings.warn(f"cannot write cache entry in {self.cache_dir} ({exc}); continuing without")


def compute_spectral(mesh: Mesh, k: int) -> SpectralShape:
    """basis.compute_spectral, imported on a miss only (a hit imports no scipy)."""
    from .basis import compute_spectral as compute

    return compute(mesh, k)


def truncate(s: SpectralShape, k: int) -> SpectralShape:
    """The same shape with only its first k eigenpairs.

    The WKS uses the first min(k, 128) eigenpairs, so below 128 it is recomputed from
    the kept ones: the result equals what `compute_spectral(mesh, k)` stores.
    """
    if s.k == k:
        return s
    from dataclasses import replace

    from .basis import wks

    evals, evecs = s.evals[:k], np.ascontiguousarray(s.evecs[:, :k])
    desc = s.wks
    if k < N_WKS:
        desc = wks(evals, evecs, mass=s.mass.astype(np.float64)).astype(np.float32)
    return replace(s, evals=evals, evecs=evecs, wks=desc)
