"""Content-addressed cache of `SpectralShape` (atomic writes, versioned, corruption-safe).

Key: sha256 of the cleaned vertex and face bytes, k, the Laplacian type and
FORMAT_VERSION; never the file name. Entries are uncompressed .npz files written
to a temporary file and renamed, loaded with allow_pickle=False.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
import warnings as _warnings
import zipfile

import numpy as np
import scipy.sparse as sp

from .mesh import Mesh
from .spectral import N_WKS, SpectralShape, compute_spectral

FORMAT_VERSION = 1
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
    """Write arrays to `path` through a temporary file in the same folder and rename."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".npz", dir=folder)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _pack(s: SpectralShape) -> dict:
    out = {name: np.asarray(getattr(s, name)) for name in _DENSE}
    out["scale"] = np.array(s.scale)
    out["format_version"] = np.array(FORMAT_VERSION)
    for name in _SPARSE:
        m = getattr(s, name).tocsr()
        out[name + "_data"], out[name + "_indices"], out[name + "_indptr"] = m.data, m.indices, m.indptr
    return out


def _unpack(z) -> SpectralShape:
    if int(z["format_version"]) != FORMAT_VERSION:
        raise ValueError("other format version")
    kw = {name: z[name] for name in _DENSE}
    n = kw["vertices"].shape[0]
    for name in _SPARSE:
        kw[name] = sp.csr_matrix((z[name + "_data"], z[name + "_indices"], z[name + "_indptr"]), shape=(n, n))
    kw["scale"] = float(z["scale"])
    s = SpectralShape(**kw)
    if s.evecs.shape != (n, s.k) or s.mass.shape != (n,) or s.wks.shape[0] != n:
        raise ValueError("inconsistent shapes")
    if not (np.isfinite(s.evecs).all() and np.isfinite(s.evals).all()):
        raise ValueError("non-finite values")
    return s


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

    def load(self, path: str, k: int):
        if not os.path.exists(path):
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                s = _unpack(z)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            _warnings.warn(f"cache entry {os.path.basename(path)} is corrupt ({type(exc).__name__}); recomputing")
            return None
        if s.k < k or (s.k != k and k < N_WKS):  # WKS depends on k below N_WKS
            return None
        return truncate(s, k)

    def get(self, mesh: Mesh, k: int = 200) -> SpectralShape:
        self.last_hit = False
        if self.cache_dir is None:
            return compute_spectral(mesh, k)
        path = self.path_for(mesh)
        s = self.load(path, k)
        if s is not None:
            self.last_hit = True
            return s
        s = compute_spectral(mesh, k)
        try:
            save_npz_atomic(path, _pack(s))
        except OSError as exc:
            _warnings.warn(f"cannot write cache entry in {self.cache_dir} ({exc.strerror}); continuing without")
        return s


def truncate(s: SpectralShape, k: int) -> SpectralShape:
    """The same shape with only its first k eigenpairs (WKS is kept as computed)."""
    if s.k == k:
        return s
    from dataclasses import replace

    return replace(s, evals=s.evals[:k], evecs=np.ascontiguousarray(s.evecs[:, :k]))
