"""Spectral operators of a shape: Laplacian and mass, eigenbasis, tangent gradients, WKS.

All quantities are computed on the shape centred and scaled to unit total area.
`SpectralShape` carries everything the network, solver and losses need.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from .errors import InputError
from .mesh import Mesh

N_WKS = 128


@dataclass
class SpectralShape:
    """Per-shape operators (n vertices, k eigenpairs); float32 except sparse indices.

    vertices: (n, 3) unit-area, centred coordinates.   faces: (m, 3).
    mass: (n,) lumped mass (sums to 1).                 evals: (k,) >= 0, ascending.
    evecs: (n, k) M-orthonormal eigenfunctions Phi; evecs_trans = Phi^T M is (k, n).
    grad_x, grad_y: (n, n) sparse tangent-gradient operators (DiffusionNet frames).
    stiffness: (n, n) sparse PSD cotangent (or robust) stiffness W.
    wks: (n, 128) wave kernel signature.   centre (3,), scale: x_unit = (x - centre) * scale.
    """

    vertices: np.ndarray
    faces: np.ndarray
    mass: np.ndarray
    evals: np.ndarray
    evecs: np.ndarray
    grad_x: sp.csr_matrix
    grad_y: sp.csr_matrix
    stiffness: sp.csr_matrix
    wks: np.ndarray
    centre: np.ndarray
    scale: float

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def k(self) -> int:
        return int(self.evals.shape[0])

    @property
    def evecs_trans(self) -> np.ndarray:
        return (self.evecs * self.mass[:, None]).T

    @property
    def area(self) -> float:
        return float(self.mass.sum())


# ----------------------------------------------------------------------------- operators


def laplacian(vertices, faces, robust=False):
    """Stiffness W (PSD, sparse) and lumped mass (n,) of a mesh or point cloud."""
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    if len(faces) == 0 or robust:
        import robust_laplacian

        if len(faces) == 0:
            W, M = robust_laplacian.point_cloud_laplacian(v)
        else:
            W, M = robust_laplacian.mesh_laplacian(v, np.ascontiguousarray(faces, dtype=np.int64))
        mass = np.asarray(M.diagonal()).ravel()
    else:
        import igl

        f = np.ascontiguousarray(faces, dtype=np.int64)
        W = -igl.cotmatrix(v, f)
        mass = np.asarray(igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI).diagonal()).ravel()
    W = sp.csr_matrix(W)
    W = 0.5 * (W + W.T)
    tiny = max(mass.mean() * 1e-8, 1e-30)
    return W.tocsr(), np.maximum(mass, tiny)


def normalise(vertices, faces, robust=False):
    """Centre (mass-weighted) and scale to unit total area; returns (v_unit, centre, scale)."""
    _, mass = laplacian(vertices, faces, robust)
    centre = (mass[:, None] * vertices).sum(0) / mass.sum()
    scale = 1.0 / np.sqrt(mass.sum())
    return (vertices - centre) * scale, centre, float(scale)


def eigenbasis(W, mass, k, shift=1e-2, tries=5):
    """k smallest eigenpairs of W phi = lambda M phi by shift-invert; retry with larger shifts."""
    n = W.shape[0]
    if k >= n:
        raise InputError(f"mesh has {n} vertices; need more than k={k} eigenfunctions (use a smaller --k)")
    M = sp.diags(mass)
    last = None
    for attempt in range(tries):
        try:
            rng = np.random.default_rng(0)
            evals, evecs = sla.eigsh(W, k=k, M=M, sigma=-shift, which="LM",
                                     v0=rng.standard_normal(n), tol=1e-7)
            if np.all(np.isfinite(evals)) and np.all(np.isfinite(evecs)):
                order = np.argsort(evals)
                evals, evecs = np.maximum(evals[order], 0.0), evecs[:, order]
                # renormalise in the M inner product (eigsh's is already close)
                norms = np.sqrt((evecs * evecs * mass[:, None]).sum(0))
                return evals, evecs / norms
        except (RuntimeError, sla.ArpackError, sla.ArpackNoConvergence, ValueError) as exc:
            last = exc
        shift *= 10.0
    raise InputError(f"eigen-solver failed after {tries} shifts ({last}); is the mesh degenerate?")


def vertex_normals(vertices, faces):
    """Area-weighted vertex normals; PCA normals for a point cloud."""
    n = len(vertices)
    if len(faces):
        fn = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                      vertices[faces[:, 2]] - vertices[faces[:, 0]])
        vn = np.zeros((n, 3))
        for c in range(3):
            np.add.at(vn, faces[:, c], fn)
    else:
        vn = _pca_normals(vertices)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    bad = norm[:, 0] < 1e-20
    vn[bad] = [0.0, 0.0, 1.0]
    norm[bad] = 1.0
    return vn / norm


def _knn(vertices, k):
    from scipy.spatial import cKDTree

    k = min(k, len(vertices) - 1)
    _, idx = cKDTree(vertices).query(vertices, k=k + 1)
    return idx[:, 1:]


def _pca_normals(vertices, k=30):
    nbr = _knn(vertices, k)
    pts = vertices[nbr] - vertices[nbr].mean(1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", pts, pts)
    _, vecs = np.linalg.eigh(cov)
    return vecs[:, :, 0]


def tangent_frames(normals):
    """Per-vertex orthonormal tangent basis (basis_x, basis_y), each (n, 3)."""
    ref = np.zeros_like(normals)
    ref[:, 0] = 1.0
    close = np.abs(normals[:, 0]) > 0.9
    ref[close] = [0.0, 1.0, 0.0]
    bx = ref - (ref * normals).sum(1, keepdims=True) * normals
    bx /= np.linalg.norm(bx, axis=1, keepdims=True)
    by = np.cross(normals, bx)
    return bx, by


def edges_of(vertices, faces, k_nn=30):
    """Directed edge list (2, E): mesh edges, or a kNN graph for a point cloud."""
    if len(faces):
        e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        e = np.unique(np.concatenate([e, e[:, ::-1]]), axis=0)
        return e.T
    nbr = _knn(vertices, k_nn)
    src = np.repeat(np.arange(len(vertices)), nbr.shape[1])
    e = np.stack([src, nbr.ravel()], 1)
    e = np.unique(np.concatenate([e, e[:, ::-1]]), axis=0)
    return e.T


def gradient_operators(vertices, faces, normals=None, eps=1e-5):
    """Sparse tangent gradient operators (grad_x, grad_y), each (n, n).

    For a function f, (grad_x f)[i], (grad_y f)[i] are the components, in vertex i's
    tangent frame, of the least-squares gradient fitted to f_j - f_i over its edges.
    """
    n = len(vertices)
    if normals is None:
        normals = vertex_normals(vertices, faces)
    bx, by = tangent_frames(normals)
    src, dst = edges_of(vertices, faces)
    d = vertices[dst] - vertices[src]
    ex = (d * bx[src]).sum(1)
    ey = (d * by[src]).sum(1)
    # per-vertex normal equations sum_j e_j e_j^T (2x2), regularised
    a = np.bincount(src, ex * ex, n)
    b = np.bincount(src, ex * ey, n)
    c = np.bincount(src, ey * ey, n)
    reg = eps * (a + c + 1e-12)
    a, c = a + reg, c + reg
    det = a * c - b * b
    ia, ib, ic = c / det, -b / det, a / det
    wx = ia[src] * ex + ib[src] * ey
    wy = ib[src] * ex + ic[src] * ey
    rows = np.concatenate([src, np.arange(n)])
    cols = np.concatenate([dst, np.arange(n)])
    gx = sp.csr_matrix((np.concatenate([wx, -np.bincount(src, wx, n)]), (rows, cols)), shape=(n, n))
    gy = sp.csr_matrix((np.concatenate([wy, -np.bincount(src, wy, n)]), (rows, cols)), shape=(n, n))
    return gx, gy


def wks(evals, evecs, n_descr=N_WKS, n_eig=128, variance=6.0, mass=None):
    """Wave kernel signature (n, n_descr) from the eigenpairs (the first, ~0, is skipped)."""
    ev = np.maximum(evals[1:n_eig], 1e-12)
    phi2 = evecs[:, 1:n_eig] ** 2
    log_ev = np.log(ev)
    e_min, e_max = log_ev[0], log_ev[-1]
    sigma = variance * (e_max - e_min) / n_descr
    e_min, e_max = e_min + 2 * sigma, e_max - 2 * sigma
    energy = np.linspace(e_min, e_max, n_descr)
    coefs = np.exp(-((energy[:, None] - log_ev[None, :]) ** 2) / (2 * sigma ** 2))
    desc = phi2 @ coefs.T / coefs.sum(1)[None, :]
    if mass is not None:  # unit L2(M) norm per channel: comparable across shapes
        desc = desc / np.sqrt((mass[:, None] * desc ** 2).sum(0, keepdims=True) + 1e-30)
    return desc


# ----------------------------------------------------------------------------- pipeline


def compute_spectral(mesh: Mesh, k: int = 200) -> SpectralShape:
    """Full spectral stage for a validated mesh (no caching)."""
    robust = mesh.needs_robust_laplacian
    if k >= mesh.n_vertices:
        raise InputError(f"{mesh.path}: mesh has {mesh.n_vertices} vertices; need more than "
                         f"k={k} eigenfunctions (use a smaller --k)")
    v, centre, scale = normalise(mesh.vertices, mesh.faces, robust)
    W, mass = laplacian(v, mesh.faces, robust)
    try:
        evals, evecs = eigenbasis(W, mass, k)
    except InputError as exc:
        raise InputError(f"{mesh.path}: {exc}") from None
    gx, gy = gradient_operators(v, mesh.faces)
    desc = wks(evals, evecs, mass=mass)
    f32 = np.float32
    return SpectralShape(
        vertices=v.astype(f32), faces=mesh.faces.astype(np.int64), mass=mass.astype(f32),
        evals=evals.astype(f32), evecs=evecs.astype(f32), grad_x=gx.astype(f32),
        grad_y=gy.astype(f32), stiffness=W.astype(f32), wks=desc.astype(f32),
        centre=centre.astype(np.float64), scale=scale)
