"""Spectral operators against facts that a wrong implementation would miss."""
import numpy as np
import pytest
import scipy.sparse as sp

from conftest import grid, icosphere
from fmatch_cli.spectral import basis as spectral
from fmatch_cli.errors import InputError
from fmatch_cli.io.mesh import validate
from fmatch_cli.spectral.basis import compute_spectral, eigenbasis, gradient_operators, laplacian, wks

# l(l+1) with multiplicity 2l+1: the spectrum of the unit sphere
SPHERE = np.concatenate([[l * (l + 1)] * (2 * l + 1) for l in range(5)])  # 25 values


def _rotation(seed=0):
    q, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_unit_sphere_eigenvalues_approach_l_l_plus_1_with_multiplicities():
    errs = []
    for sub in (3, 4):
        v, f = icosphere(sub)  # unit radius: NOT unit area
        W, mass = laplacian(v, f)
        evals, evecs = eigenbasis(W, mass, 25)
        errs.append(np.abs(evals - SPHERE).max())
        # multiplicities 1, 3, 5, 7, 9: tight clusters, clear gaps between them
        for l in range(5):
            cl = evals[l * l:(l + 1) ** 2]
            assert np.ptp(cl) < 0.02 * max(l * (l + 1), 1), (l, cl)
        assert np.all(np.diff(evals[[0, 1, 4, 9, 16]]) > 1.5)
    assert errs[1] < 0.35 * errs[0]  # converges (O(h^2): 4x per subdivision)
    assert errs[1] < 0.2  # l(l+1) = 20 is within 1 %
    assert abs(evals[0]) < 1e-8


def test_unit_area_scaling_of_the_spectrum(fine_sphere):
    """compute_spectral works on the unit-area shape: eigenvalues are l(l+1) * 4 pi."""
    v, f = fine_sphere
    s = compute_spectral(validate("s.off", 3.7 * v + 5.0, f), k=16)  # any size and place
    np.testing.assert_allclose(s.area, 1.0, rtol=1e-5)
    np.testing.assert_allclose(s.evals / (4 * np.pi), SPHERE[:16], atol=0.1)
    np.testing.assert_allclose(s.vertices.mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(s.centre, 5.0, atol=1e-9)
    np.testing.assert_allclose((3.7 * v + 5 - s.centre) * s.scale, s.vertices, atol=1e-5)


def test_eigenvectors_are_mass_orthonormal_and_solve_the_problem(example_mesh):
    s = compute_spectral(example_mesh, k=60)
    assert s.evecs.dtype == np.float32 and s.evecs.shape == (example_mesh.n_vertices, 60)
    gram = s.evecs_trans @ s.evecs  # Phi^T M Phi
    np.testing.assert_allclose(gram, np.eye(60), atol=2e-5)
    W, _ = laplacian(example_mesh.vertices, example_mesh.faces)  # scale invariant, float64
    phi = s.evecs.astype(np.float64)
    res = W @ phi - (phi * s.mass[:, None]) * s.evals
    rel = np.sqrt((res ** 2 / s.mass[:, None]).sum(0)) / (s.evals + 1)
    assert rel.max() < 1e-3
    assert np.all(s.evals >= 0) and np.all(np.diff(s.evals) >= 0) and s.evals[0] < 1e-6
    # the first eigenfunction of a connected shape is constant
    np.testing.assert_allclose(np.abs(phi[:, 0]), 1.0, rtol=1e-4)  # unit area: constant 1


def test_mass_and_stiffness_facts(fine_sphere):
    v, f = fine_sphere
    W, mass = laplacian(v, f)
    tri = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    np.testing.assert_allclose(mass.sum(), tri.sum(), rtol=1e-12)  # total mass = area
    assert abs(tri.sum() - 4 * np.pi) < 0.01 * 4 * np.pi
    assert abs(W - W.T).max() < 1e-12  # symmetric
    np.testing.assert_allclose(W @ np.ones(len(v)), 0, atol=1e-10)  # constants in the kernel
    x = np.random.default_rng(0).standard_normal(len(v))
    assert x @ (W @ x) > 0  # PSD
    # Dirichlet energy of z on the unit sphere: integral |grad z|^2 = 8 pi / 3
    z = v[:, 2]
    np.testing.assert_allclose(z @ (W @ z), 8 * np.pi / 3, rtol=0.01)


def test_eigsh_and_block_solvers_agree_and_retry(example_mesh, monkeypatch):
    W, mass = laplacian(example_mesh.vertices, example_mesh.faces)
    e1, p1 = eigenbasis(W, mass, 40)
    e2, p2 = eigenbasis(W, mass, 40, method="arpack")
    np.testing.assert_allclose(e1, e2, rtol=1e-7, atol=1e-9)
    overlap = np.abs((p1 * mass[:, None]).T @ p2)
    np.testing.assert_allclose(np.diag(overlap), 1, atol=1e-6)  # same functions up to sign
    calls = []
    real = spectral.block_lanczos

    def flaky(*a, **kw):
        calls.append(a[3])  # the shift
        if len(calls) == 1:
            raise RuntimeError("factor is exactly singular")
        return real(*a, **kw)

    monkeypatch.setattr(spectral, "block_lanczos", flaky)
    e3, _ = eigenbasis(W, mass, 40)
    assert len(calls) == 2 and calls[1] == 10 * calls[0]  # retried with a larger shift
    np.testing.assert_allclose(e3, e1, rtol=1e-7, atol=1e-9)

    def broken(*a, **kw):
        raise RuntimeError("no")

    monkeypatch.setattr(spectral, "block_lanczos", broken)
    monkeypatch.setattr(spectral.sla, "eigsh", broken)
    with pytest.raises(InputError, match="eigen-solver failed"):
        eigenbasis(W, mass, 40)


def test_disconnected_spectrum_is_the_union_of_the_pieces():
    """Identical pieces give eigenvalues of high multiplicity: solved piece by piece."""
    va, fa = icosphere(2)  # 162 vertices
    v = np.vstack([va + 3 * i for i in range(6)] + [2 * va + 20])
    f = np.vstack([fa + len(va) * i for i in range(7)])
    W, mass = laplacian(v, f)
    evals, evecs = eigenbasis(W, mass, 60)
    d = 1 / np.sqrt(mass)
    ref = np.linalg.eigvalsh(W.toarray() * d[:, None] * d[None, :])[:60]
    np.testing.assert_allclose(evals, ref, atol=1e-8)
    assert np.sum(evals < 1e-8) == 7  # one zero per piece
    np.testing.assert_allclose((evecs * mass[:, None]).T @ evecs, np.eye(60), atol=1e-10)


def test_gradient_of_a_linear_function_on_a_plane_is_exact():
    v, f = grid(15, 12, jitter=0.3)
    g = np.array([0.7, -1.3, 0.0])
    gx, gy = gradient_operators(v, f)
    fx = v @ g
    bx, by = spectral.tangent_frames(spectral.vertex_normals(v, f))
    np.testing.assert_allclose(gx @ fx, (bx * g).sum(1), atol=1e-4)
    np.testing.assert_allclose(gy @ fx, (by * g).sum(1), atol=1e-4)
    np.testing.assert_allclose(gx @ np.ones(len(v)), 0, atol=1e-12)  # constants have no gradient


def test_gradient_of_a_linear_function_on_a_sphere_is_its_tangential_part(fine_sphere):
    v, f = fine_sphere
    g = np.array([0.3, -0.5, 0.8])
    gx, gy = gradient_operators(v, f)
    n = spectral.vertex_normals(v, f)
    bx, by = spectral.tangent_frames(n)
    np.testing.assert_allclose((bx * n).sum(1), 0, atol=1e-12)
    np.testing.assert_allclose((bx * by).sum(1), 0, atol=1e-12)
    tangential = g - (n @ g)[:, None] * n
    got = (gx @ (v @ g))[:, None] * bx + (gy @ (v @ g))[:, None] * by
    err = np.linalg.norm(got - tangential, axis=1)
    assert np.median(err) < 0.01 and err.max() < 0.05
    # and it converges with refinement
    v3, f3 = icosphere(3)
    n3 = spectral.vertex_normals(v3, f3)
    gx3, gy3 = gradient_operators(v3, f3)
    b3x, b3y = spectral.tangent_frames(n3)
    got3 = (gx3 @ (v3 @ g))[:, None] * b3x + (gy3 @ (v3 @ g))[:, None] * b3y
    err3 = np.linalg.norm(got3 - (g - (n3 @ g)[:, None] * n3), axis=1)
    assert err.max() < 0.6 * err3.max()


def test_point_cloud_gradient_and_spectrum(sphere):
    v, _ = sphere
    m = validate("pc.ply", v, np.zeros((0, 3), int))
    s = compute_spectral(m, k=9)
    np.testing.assert_allclose(s.evals / (4 * np.pi), SPHERE[:9], atol=0.25)
    g = np.array([1.0, 2.0, -0.5])
    n = spectral.vertex_normals(v, [])
    assert np.abs(np.abs((n * v).sum(1)) - 1).max() < 0.01  # PCA normals are radial
    gx, gy = gradient_operators(v, [])
    bx, by = spectral.tangent_frames(n)
    got = (gx @ (v @ g))[:, None] * bx + (gy @ (v @ g))[:, None] * by
    assert np.median(np.linalg.norm(got - (g - (n @ g)[:, None] * n), axis=1)) < 0.1


def test_wks_is_invariant_to_rigid_motion_and_vertex_permutation(example_mesh):
    m = example_mesh
    s0 = compute_spectral(m, k=60)
    R = _rotation(3)
    moved = validate("moved.obj", m.vertices @ R.T + [10.0, -3.0, 2.0], m.faces)
    s1 = compute_spectral(moved, k=60)
    perm = np.random.default_rng(0).permutation(m.n_vertices)
    inv = np.argsort(perm)
    shuffled = validate("perm.obj", m.vertices[perm], inv[m.faces])
    s2 = compute_spectral(shuffled, k=60)
    scale = np.abs(s0.wks).max()
    np.testing.assert_allclose(s1.wks, s0.wks, atol=1e-3 * scale)
    np.testing.assert_allclose(s2.wks, s0.wks[perm], atol=1e-3 * scale)
    np.testing.assert_allclose(s1.evals, s0.evals, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(s2.evals, s0.evals, rtol=1e-4, atol=1e-4)
    # the WKS separates points: it is not (nearly) constant
    assert s0.wks.std(0).min() > 0.01 * s0.wks.mean()
    assert s0.wks.shape == (m.n_vertices, spectral.N_WKS) and np.isfinite(s0.wks).all()


def test_wks_edge_cases():
    evals = np.array([0.0, 0.0, 5.0])  # two pieces, one non-constant function
    evecs = np.random.default_rng(0).standard_normal((10, 3))
    d = wks(evals, evecs, n_descr=8)
    assert d.shape == (10, 8) and np.isfinite(d).all()
    d = wks(np.zeros(3), evecs, n_descr=8, mass=np.full(10, 0.1))
    assert np.isfinite(d).all()


def test_compute_spectral_fields_and_robust_paths(tmp_path):
    v, f = icosphere(2)
    a, b = f[0, 0], f[0, 1]
    far = int(np.argmax(np.linalg.norm(v - v[a], axis=1)))
    nm_faces = np.vstack([f, [[a, b, far]]])  # a third triangle on an edge: non-manifold
    m = validate("nm.obj", v, nm_faces)
    assert m.non_manifold
    s = compute_spectral(m, k=10)
    assert s.k == 10 and s.n_vertices == len(v)
    for name in ("vertices", "mass", "evals", "evecs", "wks"):
        assert getattr(s, name).dtype == np.float32, name
    for name in ("grad_x", "grad_y", "stiffness"):
        assert sp.issparse(getattr(s, name)) and getattr(s, name).dtype == np.float32
    np.testing.assert_allclose(s.evecs_trans @ s.evecs, np.eye(10), atol=1e-5)
    np.testing.assert_allclose(s.evals[1:4] / (4 * np.pi), 2, rtol=0.1)
    with pytest.raises(InputError, match="k=200"):
        compute_spectral(m, k=200)


def test_large_piece_with_specks(fine_sphere):
    """A scan with floating specks: the big piece is solved iteratively for k eigenpairs,
    the specks densely; the merged spectrum is the big piece's plus one zero per speck."""
    v, f = fine_sphere
    tet = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]]) + 3
    tf = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])
    V = np.vstack([v, tet, tet + 1])
    F = np.vstack([f, tf + len(v), tf + len(v) + 4])
    W, mass = laplacian(V, F)
    evals, evecs = eigenbasis(W, mass, 40)
    Wb, mb = laplacian(v, f)
    ref, _ = eigenbasis(Wb, mb, 38)
    np.testing.assert_allclose(evals[:3], 0, atol=1e-8)
    np.testing.assert_allclose(evals[3:], ref[1:], rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose((evecs * mass[:, None]).T @ evecs, np.eye(40), atol=1e-8)
