"""Spectral operators of a shape: Laplacian and mass, eigenbasis, tangent gradients, WKS.

All quantities are computed on the shape centred and scaled to unit total area.
`SpectralShape` (spectral/shape.py) carries everything the network, solver and losses need.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla
from scipy.sparse.csgraph import connected_components

from ..errors import InputError
from ..io.mesh import Mesh, unique_edges
from .shape import N_WKS, SpectralShape

# ----------------------------------------------------------------------------- operators


def laplacian(vertices, faces, robust=False):
    """Stiffness W (PSD, sparse, symmetric) and lumped mass (n,) of a mesh or point cloud.

    Cotangent W and Voronoi (mixed) lumped mass from libigl for manifold meshes;
    the tufted mesh Laplacian or the point-cloud Laplacian of robust-laplacian
    (Sharp & Crane 2020) for non-manifold meshes (robust=True) and point clouds.
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    n = len(v)
    try:
        if len(faces) == 0 or robust:
            import robust_laplacian

            if len(faces) == 0:
                W, M = robust_laplacian.point_cloud_laplacian(v, n_neighbors=int(min(30, n - 1)))
            else:
                W, M = robust_laplacian.mesh_laplacian(v, np.ascontiguousarray(faces, dtype=np.int64))
            mass = np.asarray(M.diagonal()).ravel()
        else:
            import igl

            f = np.ascontiguousarray(faces, dtype=np.int64)
            W = -igl.cotmatrix(v, f)
            mass = np.asarray(igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI).diagonal()).ravel()
    except (RuntimeError, ValueError) as exc:
        raise InputError(f"cannot build the Laplacian ({str(exc).splitlines()[0][:100]})") from None
    W = sp.csr_matrix(W, dtype=np.float64)
    W = (0.5 * (W + W.T)).tocsr()
    W.eliminate_zeros()
    if not (np.all(np.isfinite(W.data)) and np.all(np.isfinite(mass))):
        raise InputError("the Laplacian has non-finite entries (degenerate triangles?)")
    tiny = max(float(mass.mean()) * 1e-8, 1e-300)
    return W, np.maximum(mass, tiny)


def normalise(vertices, faces, robust=False, mass=None):
    """Centre (mass-weighted) and scale to unit total area; returns (v_unit, centre, scale)."""
    if mass is None:
        _, mass = laplacian(vertices, faces, robust)
    centre = (mass[:, None] * vertices).sum(0) / mass.sum()
    scale = 1.0 / np.sqrt(mass.sum())
    return (vertices - centre) * scale, centre, float(scale)


def _dense_eigs(W, mass, k):
    import scipy.linalg as sl

    d = 1.0 / np.sqrt(mass)
    A = W.toarray() * d[:, None] * d[None, :]
    evals, y = sl.eigh(0.5 * (A + A.T), subset_by_index=(0, k - 1))
    return evals, y * d[:, None]


def _orthonormalise(Z, basis, rng, drop=1e-10):
    """Orthonormalise the columns of Z (already orthogonal to `basis`) by Cholesky QR
    twice; returns (Q, R) with Z = Q R. Directions that vanish (an invariant subspace
    was reached) are replaced by random ones orthogonal to everything, with zero R rows."""
    G = Z.T @ Z
    scale = np.sqrt(max(float(np.max(np.diag(G))), 1e-300))
    try:
        R = np.linalg.cholesky(0.5 * (G + G.T)).T
        if np.min(np.abs(np.diag(R))) > 1e-7 * scale:
            Q = Z @ np.linalg.inv(R)
            G2 = Q.T @ Q
            R2 = np.linalg.cholesky(0.5 * (G2 + G2.T)).T
            return Q @ np.linalg.inv(R2), R2 @ R
    except np.linalg.LinAlgError:
        pass
    # rank-revealing path (rare): Householder QR, replace the tiny directions
    Q, R = np.linalg.qr(Z)
    bad = np.abs(np.diag(R)) <= drop * max(scale, 1e-300)
    if bad.any():
        R[bad, :] = 0.0
        for i in np.flatnonzero(bad):
            x = rng.standard_normal(Z.shape[0])
            for _ in range(2):
                x -= basis @ (basis.T @ x)
                x -= Q @ (Q.T @ x)
            Q[:, i] = x / np.linalg.norm(x)
    return Q, R


def block_lanczos(W, mass, k, sigma, solve, block=8, max_basis=None, tol=1e-8,
                  max_solves=None, seed=0):
    """k smallest eigenpairs of W x = lambda M x (M = diag(mass)) by thick-restart block
    Lanczos on the shift-invert operator (W + sigma M)^-1 M.

    Works on the M^1/2-scaled problem, so the basis is Euclidean-orthonormal and all the
    orthogonalisation is BLAS3 (ARPACK's single-vector reorthogonalisation is BLAS2 and
    dominated the run time on large meshes). ``solve(B)`` applies (W + sigma M)^-1 to the
    columns of B.
    Convergence (||OP x - mu x|| <= tol * mu for the k wanted Ritz pairs) is tested after
    every block (every few blocks on small meshes, where the test costs more than a solve).
    Raises RuntimeError when it does not converge within ``max_solves``.
    """
    n = W.shape[0]
    b = int(block)
    d = np.sqrt(mass)
    rng = np.random.default_rng(seed)
    if max_basis is None:
        max_basis = max(3 * k, k + 10 * b)
    mmax = int(min(max_basis, n - b))
    # Ritz checks cost an eigh of the projected matrix: on small meshes, where solves
    # are cheap, check only every few blocks
    every = max(1, min(8, 40000 // max(n, 1)))
    since = every
    if max_solves is None:
        max_solves = 12 * k + 50 * b
    Q = np.empty((n, mmax + b))
    H = np.zeros((mmax + b, mmax + b))
    Q[:, :b], _ = _orthonormalise(rng.standard_normal((n, b)), Q[:, :0], rng)
    j = 0            # start of the block to expand next
    restart_block = True  # the next block couples to every earlier vector
    nsolve = 0
    while True:
        hi = j + b
        Z = d[:, None] * solve(d[:, None] * Q[:, j:hi])
        nsolve += b
        if not np.all(np.isfinite(Z)):
            raise RuntimeError("non-finite values in the shift-invert solve")
        # local pass (the last two blocks: Lanczos), then one full pass; a third where the
        # full pass still cancelled a lot (DGKS criterion)
        lo = 0 if restart_block else max(0, j - b)
        C = Q[:, lo:hi].T @ Z
        Z -= Q[:, lo:hi] @ C
        H[lo:hi, j:hi] = C
        for _ in range(2):
            before = np.linalg.norm(Z, axis=0)
            C = Q[:, :hi].T @ Z
            Z -= Q[:, :hi] @ C
            H[:hi, j:hi] += C
            if np.all(np.linalg.norm(Z, axis=0) > 0.7 * before):
                break
        restart_block = False
        Qn, R = _orthonormalise(Z, Q[:, :hi], rng)
        Q[:, hi:hi + b] = Qn
        H[hi:hi + b, j:hi] = R
        j = hi
        since += 1
        if (hi >= k + b and since >= every) or hi + b > mmax:
            since = 0
            Hs = H[:hi, :hi]
            mu, Y = np.linalg.eigh(0.5 * (Hs + Hs.T))
            mu, Y = mu[::-1], Y[:, ::-1]
            B = H[hi:hi + b, hi - b:hi] @ Y[hi - b:hi, :]
            res = np.linalg.norm(B, axis=0)
            if np.all(res[:k] <= tol * np.abs(mu[:k])) and hi >= k:
                X = (Q[:, :hi] @ Y[:, :k]) / d[:, None]
                return 1.0 / mu[:k] - sigma, X, nsolve
            if nsolve >= max_solves:
                raise RuntimeError(f"block Lanczos did not converge in {nsolve} solves")
            if hi + b > mmax:  # thick restart: keep the best Ritz vectors
                keep = min(max(k + (mmax - k) // 2, k + b), mmax - b)
                Q[:, :keep] = Q[:, :hi] @ Y[:, :keep]
                Q[:, keep:keep + b] = Q[:, hi:hi + b]
                H[:] = 0.0
                H[:keep, :keep] = np.diag(mu[:keep])
                H[keep:keep + b, :keep] = B[:, :keep]
                j = keep
                restart_block = True


def eigenbasis(W, mass, k, shift=1e-2, tries=5, method="block"):
    """k smallest eigenpairs of W phi = lambda M phi (generalised, M = diag(mass)).

    Shift-invert near 0 with a sparse LU of W + shift M (symmetric mode, no pivoting:
    W + shift M is positive definite): block Lanczos (``method="block"``, default) or
    ARPACK's eigsh (``method="arpack"``, also the last resort). On failure the shift
    grows tenfold, ``tries`` times. Small problems use dense LAPACK. Eigenvalues are
    clamped to >= 0, sorted; eigenvectors are M-orthonormal.

    A disconnected W (pieces of a mesh, or of a point cloud's graph) is solved piece by
    piece and the spectra merged: the spectrum of a union is the union of the spectra,
    and identical pieces would otherwise give eigenvalues of a multiplicity no Krylov
    solver resolves. Each piece gets a share of k by its area (Weyl's law), doubled
    until its largest computed eigenvalue is above the merged k-th one.
    """
    n = W.shape[0]
    if k >= n:
        raise InputError(f"mesh has {n} vertices; need more than k={k} eigenfunctions (use a smaller --k)")
    W = sp.csr_matrix(W)
    ncomp, labels = connected_components(W, directed=False)
    if ncomp == 1:
        return _finish(*_eigs_connected(W, mass, k, shift, tries, method), mass)
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(ncomp + 1))
    pieces = [order[bounds[c]:bounds[c + 1]] for c in range(ncomp)]
    area = np.bincount(labels, mass, ncomp) / mass.sum()
    # no piece can contribute more than k: the largest piece of a mesh with a few
    # specks gets exactly k, not a Weyl share above it
    want = [int(min(len(p), k, np.ceil(1.5 * k * a) + 8)) for p, a in zip(pieces, area)]
    got = [None] * ncomp
    while True:
        for c, p in enumerate(pieces):
            if got[c] is None or got[c][0].shape[0] < want[c]:
                Wc = W[p][:, p]
                if want[c] >= len(p) - 1 or len(p) <= 1000:
                    want[c] = min(want[c], len(p))
                    got[c] = _dense_eigs(Wc, mass[p], want[c])
                else:
                    got[c] = _eigs_connected(Wc, mass[p], want[c], shift, tries, method)
        allev = np.concatenate([g[0] for g in got])
        kth = np.sort(allev)[k - 1]
        grow = [c for c in range(ncomp)
                if want[c] < min(len(pieces[c]), k) and got[c][0].max() <= kth * (1 + 1e-9) + 1e-12]
        if not grow:
            break
        for c in grow:
            want[c] = min(len(pieces[c]), k, 2 * want[c])
    piece = np.concatenate([np.full(len(g[0]), c) for c, g in enumerate(got)])
    col = np.concatenate([np.arange(len(g[0])) for g in got])
    sel = np.argsort(allev, kind="stable")[:k]
    evals = allev[sel]
    evecs = np.zeros((n, k))
    for i, (c, j) in enumerate(zip(piece[sel], col[sel])):
        evecs[pieces[c], i] = got[c][1][:, j]
    return _finish(evals, evecs, mass)


def _eigs_connected(W, mass, k, shift=1e-2, tries=5, method="block"):
    """Eigenpairs (unsorted, unclamped) of one connected W: dense, block Lanczos or eigsh."""
    n = W.shape[0]
    block = 8
    max_basis = max(3 * k, k + 10 * block)
    if n <= 1000 or n < max_basis + 2 * block:
        try:
            return _dense_eigs(W, mass, k)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise InputError(f"eigen-solver failed ({exc}); is the mesh degenerate?") from None
    M = sp.diags(mass)
    last = None
    for attempt in range(tries):
        use = "arpack" if (method == "arpack" or attempt == tries - 1) else "block"
        try:
            lu = sla.splu((W + shift * M).tocsc(), permc_spec="COLAMD", diag_pivot_thresh=0.0,
                          options=dict(SymmetricMode=True))
            if use == "block":
                evals, evecs, _ = block_lanczos(W, mass, k, shift, lu.solve, block=block,
                                                max_basis=max_basis, seed=attempt)
            else:
                op = sla.LinearOperator((n, n), matvec=lu.solve, dtype=np.float64)
                evals, evecs = sla.eigsh(W, k=k, M=M, sigma=-shift, which="LM", OPinv=op,
                                         v0=np.random.default_rng(attempt).standard_normal(n),
                                         tol=1e-8)
            if np.all(np.isfinite(evals)) and np.all(np.isfinite(evecs)):
                return evals, evecs
            last = "non-finite eigenpairs"
        except (RuntimeError, np.linalg.LinAlgError, sla.ArpackError, ValueError) as exc:
            last = exc
        shift *= 10.0
    raise InputError(f"eigen-solver failed after {tries} shifts ({last}); is the mesh degenerate?")


def _finish(evals, evecs, mass):
    order = np.argsort(evals, kind="stable")
    evals, evecs = np.maximum(evals[order], 0.0), evecs[:, order]
    norms = np.sqrt((evecs * evecs * mass[:, None]).sum(0))
    return evals, evecs / np.maximum(norms, 1e-300)


def vertex_normals(vertices, faces):
    """Area-weighted vertex normals; PCA normals for a point cloud."""
    n = len(vertices)
    if len(faces):
        fn = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                      vertices[faces[:, 2]] - vertices[faces[:, 0]])
        idx = faces.reshape(-1)
        rep = np.repeat(fn, 3, axis=0)
        vn = np.stack([np.bincount(idx, rep[:, c], n) for c in range(3)], axis=1)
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
    """Per-vertex orthonormal tangent basis (basis_x, basis_y), each (n, 3), as DiffusionNet:
    x is the projection of (1, 0, 0) (or (0, 1, 0) near it) onto the tangent plane,
    y = normal x basis_x."""
    ref = np.zeros_like(normals)
    ref[:, 0] = 1.0
    close = np.abs(normals[:, 0]) > 0.9
    ref[close] = [0.0, 1.0, 0.0]
    bx = ref - (ref * normals).sum(1, keepdims=True) * normals
    bx /= np.linalg.norm(bx, axis=1, keepdims=True)
    by = np.cross(normals, bx)
    return bx, by


def _sym_unique(src, dst, n):
    """Unique directed pairs of both orientations of the edges (src, dst), i != j."""
    a = np.concatenate([src, dst]).astype(np.int64)
    b = np.concatenate([dst, src]).astype(np.int64)
    key = np.unique(a * np.int64(n) + b)
    s, t = key // n, key % n
    keep = s != t
    return np.stack([s[keep], t[keep]])


def edges_of(vertices, faces, k_nn=30):
    """Directed edge list (2, E), both orientations: mesh edges, or a kNN graph for a
    point cloud."""
    n = len(vertices)
    if len(faces):
        e = unique_edges(np.asarray(faces, dtype=np.int64), n)[0]
        return _sym_unique(e[:, 0], e[:, 1], n)
    nbr = _knn(vertices, k_nn)
    src = np.repeat(np.arange(n), nbr.shape[1])
    return _sym_unique(src, nbr.ravel(), n)


def gradient_operators(vertices, faces, eps=1e-5):
    """Sparse tangent gradient operators (grad_x, grad_y), each (n, n).

    As DiffusionNet's build_grad: for a function f, (grad_x f)[i], (grad_y f)[i] are the
    components, in vertex i's tangent frame, of the least-squares gradient fitted to
    f_j - f_i over the edges (i, j) projected onto that frame. The 2x2 normal equations
    are regularised by eps * trace (relative, so the result does not depend on the mesh
    resolution; DiffusionNet uses an absolute 1e-5).
    """
    v = np.asarray(vertices, dtype=np.float64)
    n = len(v)
    normals = vertex_normals(v, faces)
    bx, by = tangent_frames(normals)
    src, dst = edges_of(v, faces)
    dvec = v[dst] - v[src]
    ex = np.einsum("ij,ij->i", dvec, bx[src])
    ey = np.einsum("ij,ij->i", dvec, by[src])
    a = np.bincount(src, ex * ex, n)
    b = np.bincount(src, ex * ey, n)
    c = np.bincount(src, ey * ey, n)
    reg = eps * (a + c) + 1e-300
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


def partial_count(k: int, area_ratio: float) -> int:
    """How many of a part's first k eigenfunctions correspond to the full shape's first k: about
    k * area_ratio by Weyl's law (the slope of Rodola et al. 2017; nn.losses.partial_diag's
    target and fmaps.confidence.slanted's diagonal)."""
    return max(1, min(k, int(round(k * area_ratio))))


def wks(evals, evecs, n_descr=N_WKS, n_eig=128, variance=6.0, mass=None):
    """Wave kernel signature (n, n_descr) from the first n_eig eigenpairs (Aubry et al. 2011,
    log-energy grid as in URSSM); the (near-)zero eigenvalues of constant / piecewise-constant
    functions are skipped. With ``mass``, each channel is scaled to unit L2(M) norm."""
    evals = np.asarray(evals, dtype=np.float64)[:n_eig]
    evecs = np.asarray(evecs, dtype=np.float64)[:, :n_eig]
    thresh = max(1e-5, 1e-8 * float(evals.max(initial=0.0)))
    keep = evals > thresh
    if not keep.any():  # no non-constant eigenfunction: a flat signature
        return np.ones((evecs.shape[0], n_descr)) / np.sqrt(max(float(np.sum(mass)), 1e-300)
                                                             if mass is not None else 1.0)
    log_ev = np.log(evals[keep])
    phi2 = evecs[:, keep] ** 2
    e_min, e_max = float(log_ev.min()), float(log_ev.max())
    sigma = variance * (e_max - e_min) / n_descr
    if sigma <= 1e-6:  # one distinct eigenvalue
        sigma = 1.0
    e_min, e_max = e_min + 2 * sigma, e_max - 2 * sigma
    if e_max < e_min:
        e_min = e_max = 0.5 * (e_min + e_max)
    energy = np.linspace(e_min, e_max, n_descr)
    coefs = np.exp(-((energy[:, None] - log_ev[None, :]) ** 2) / (2 * sigma ** 2))
    desc = phi2 @ (coefs / np.maximum(coefs.sum(1, keepdims=True), 1e-300)).T
    if mass is not None:  # unit L2(M) norm per channel: comparable across shapes
        desc = desc / np.sqrt((mass[:, None] * desc ** 2).sum(0, keepdims=True) + 1e-30)
    return desc


# ----------------------------------------------------------------------------- pipeline


def compute_spectral(mesh: Mesh, k: int = 200) -> SpectralShape:
    """Full spectral stage for a validated mesh (no caching).

    The Laplacian is built once: cotangent (and robust) stiffness is scale invariant and
    the lumped mass scales with the area, so the unit-area operators follow exactly.
    """
    robust = mesh.needs_robust_laplacian
    if k >= mesh.n_vertices:
        raise InputError(f"{mesh.path}: mesh has {mesh.n_vertices} vertices; need more than "
                         f"k={k} eigenfunctions (use a smaller --k)")
    try:
        W, mass0 = laplacian(mesh.vertices, mesh.faces, robust)
    except InputError as exc:
        raise InputError(f"{mesh.path}: {exc}") from None
    v, centre, scale = normalise(mesh.vertices, mesh.faces, robust, mass=mass0)
    mass = mass0 * scale ** 2
    try:
        evals, evecs = eigenbasis(W, mass, k)
    except InputError as exc:
        raise InputError(f"{mesh.path}: {exc}") from None
    gx, gy = gradient_operators(v, mesh.faces)
    f32 = np.float32
    evecs32 = evecs.astype(f32)
    evals32 = evals.astype(f32)
    mass32 = mass.astype(f32)
    # WKS from the stored (float32) eigenpairs, so a cache entry truncated to fewer
    # eigenpairs gives exactly what a fresh computation gives
    desc = wks(evals32, evecs32, mass=mass32.astype(np.float64))
    return SpectralShape(
        vertices=v.astype(f32), faces=mesh.faces.astype(np.int64), mass=mass32,
        evals=evals32, evecs=evecs32, grad_x=gx.astype(f32),
        grad_y=gy.astype(f32), stiffness=W.astype(f32), wks=desc.astype(f32),
        centre=centre.astype(np.float64), scale=scale)
