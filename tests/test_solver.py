"""The self-adaptive functional map solver and the map utilities."""
import math
import unittest

import numpy as np
import torch

torch.set_num_threads(1)  # more threads than free cores spin-wait

from fmatch_cli.fmaps.maps import fmap_to_p2p, nn_query, p2p_to_fmap
from fmatch_cli.nn.fmap_solver import RegularizedFMSolver, _RowSolve, resolvent_mask, safe_pow


def _shape_pair(n=300, k=20, seed=0):
    """A random M-orthonormal basis on X and the same basis on a vertex permutation Y."""
    g = torch.Generator().manual_seed(seed)
    mass = torch.rand(n, generator=g, dtype=torch.float64) + 0.5
    mass = mass / mass.sum()
    Q, _ = torch.linalg.qr(torch.randn(n, k, generator=g, dtype=torch.float64))
    # M-orthonormalise: Phi = M^-1/2 Q
    evecs = Q / mass.sqrt()[:, None]
    evals = torch.cat([torch.zeros(1, dtype=torch.float64), torch.linspace(1, 50, k - 1, dtype=torch.float64)])
    perm = torch.randperm(n, generator=g)
    return evecs, mass, evals, perm


class TestSolver(unittest.TestCase):
    def test_theorem_3_2_exact_copies_recover_the_point_map(self):
        """Y is X with permuted vertices and F_y = F_x[perm]: with lambda = 0 the solver's C_xy
        equals the functional map induced by the point map, Phi_y^+ Pi_yx Phi_x."""
        evecs_x, mass_x, evals, perm = _shape_pair()
        k, c = evecs_x.shape[1], 64
        evecs_y, mass_y = evecs_x[perm], mass_x[perm]
        F_x = evecs_x @ torch.randn(k, c, dtype=torch.float64)
        F_y = F_x[perm]
        A_x = (evecs_x * mass_x[:, None]).T @ F_x
        A_y = (evecs_y * mass_y[:, None]).T @ F_y
        solver = RegularizedFMSolver().double()
        C = solver(A_x, A_y, evals, evals, lam=torch.tensor(0.0, dtype=torch.float64))
        C_pi = (evecs_y * mass_y[:, None]).T @ evecs_x[perm]
        self.assertLess(float((C - C_pi).abs().max().detach()), 1e-8)
        np.testing.assert_allclose(C.detach().numpy(), np.eye(k), atol=1e-8)  # same basis up to the permutation

    def test_custom_backward_matches_autograd(self):
        torch.manual_seed(1)
        k, c = 12, 20
        solver = RegularizedFMSolver(5.0, 0.4).double()
        A_x = torch.randn(k, c, dtype=torch.float64, requires_grad=True)
        A_y = torch.randn(k, c, dtype=torch.float64, requires_grad=True)
        ev = torch.cat([torch.zeros(1), torch.rand(k - 1).sort()[0] * 30]).double()
        W = torch.randn(k, k, dtype=torch.float64)
        params = [A_x, A_y, solver.log_lambda, solver.gamma_logit]
        g1 = torch.autograd.grad((solver(A_x, A_y, ev, ev * 1.1) * W).sum(), params)
        g2 = torch.autograd.grad((solver.reference(A_x, A_y, ev, ev * 1.1) * W).sum(), params)
        for a, b in zip(g1, g2):
            np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-7, atol=1e-10)
        a, b = A_x[:5, :7].detach().requires_grad_(), A_y[:5, :7].detach().requires_grad_()
        self.assertTrue(torch.autograd.gradcheck(lambda a, b: solver(a, b, ev[:5], ev[:5] * 1.1), (a, b)))

    def test_row_solve_cpu_path_and_fallback_match_a_dense_solve(self):
        """The per-row LAPACK path (positive definite systems) and the batched LU fallback (a
        system that is not positive definite) give the dense solve's values and gradients."""
        torch.manual_seed(3)
        k = 9
        for indefinite in (False, True):
            A = torch.randn(k, 2 * k, dtype=torch.float64)
            S = A @ A.T - (30.0 * torch.eye(k, dtype=torch.float64) if indefinite else 0)
            S.requires_grad_()
            D = torch.rand(k, k, dtype=torch.float64, requires_grad=True)
            B = torch.randn(k, k, dtype=torch.float64, requires_grad=True)
            lam = torch.tensor(2.0, dtype=torch.float64, requires_grad=True)
            W = torch.randn(k, k, dtype=torch.float64)
            X = _RowSolve.apply(S, D, B, lam)
            ref = torch.linalg.solve(S.unsqueeze(0) + lam * torch.diag_embed(D), B.unsqueeze(-1)).squeeze(-1)
            np.testing.assert_allclose(X.detach().numpy(), ref.detach().numpy(), rtol=1e-9, atol=1e-9)
            g1 = torch.autograd.grad((X * W).sum(), (S, D, B, lam))
            g2 = torch.autograd.grad((ref * W).sum(), (S, D, B, lam))
            for a, b in zip(g1, g2):
                np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-7, atol=1e-9)

    def test_gradients_reach_lambda_and_gamma(self):
        torch.manual_seed(2)
        k, c = 30, 40
        solver = RegularizedFMSolver()
        ev = torch.cat([torch.zeros(1), torch.linspace(1, 80, k - 1)])  # first eigenvalue exactly 0
        C = solver(torch.randn(k, c), torch.randn(k, c), ev, ev * 0.9)
        (C.square().sum()).backward()
        for p in (solver.log_lambda, solver.gamma_logit):
            self.assertTrue(torch.isfinite(p.grad).all())
            self.assertNotEqual(float(p.grad), 0.0)

    def test_parametrisation_bounds(self):
        s = RegularizedFMSolver(100.0, 0.5)
        with torch.no_grad():
            self.assertAlmostEqual(float(s.lam), 100.0, places=3)
            self.assertAlmostEqual(float(s.gamma), 0.5, places=6)
            s.gamma_logit.fill_(50.0)
            s.log_lambda.fill_(-50.0)
            self.assertLessEqual(float(s.gamma), 1.0)
            self.assertGreater(float(s.lam), 0.0)

    def test_safe_pow_and_mask(self):
        x = torch.tensor([0.0, 0.25, 1.0])
        g = torch.tensor(0.5, requires_grad=True)
        y = safe_pow(x, g)
        np.testing.assert_allclose(y.detach().numpy(), [0.0, 0.5, 1.0], atol=1e-7)
        y.sum().backward()
        self.assertTrue(torch.isfinite(g.grad))
        ev = torch.linspace(0, 10, 5)
        m = resolvent_mask(ev, ev, torch.tensor(0.5))
        self.assertEqual(tuple(m.shape), (5, 5))
        np.testing.assert_allclose(m.diagonal().numpy(), 0.0, atol=1e-12)  # equal eigenvalues: no penalty
        self.assertTrue(bool((m >= 0).all()))
        self.assertGreater(float(m[0, -1]), float(m[0, 1]))  # farther eigenvalues: larger penalty


class TestMaps(unittest.TestCase):
    def test_nn_query_matches_brute_force(self):
        torch.manual_seed(0)
        q, d = torch.randn(500, 7), torch.randn(300, 7)
        expect = torch.cdist(q, d).argmin(1)
        self.assertTrue(torch.equal(nn_query(q, d, chunk=64), expect))

    def test_fmap_round_trip_of_a_permutation(self):
        evecs_x, mass_x, _, perm = _shape_pair(n=200, k=15)
        evecs_x, mass_x = evecs_x.float(), mass_x.float()
        evecs_y = evecs_x[perm]
        # p2p_xy: vertex i of X is vertex inv[i] of Y
        inv = torch.argsort(perm)
        C_yx = p2p_to_fmap(inv, (evecs_x * mass_x[:, None]).T, evecs_y)
        np.testing.assert_allclose(C_yx.numpy(), np.eye(15), atol=1e-4)
        self.assertTrue(torch.equal(fmap_to_p2p(C_yx, evecs_x, evecs_y), inv))

    def test_feature_embedding_keeps_feature_distances(self):
        from fmatch_cli.fmaps.maps import feature_embedding

        g = torch.Generator().manual_seed(0)
        F_a, F_b = torch.randn(60, 16, generator=g, dtype=torch.float64), torch.randn(50, 16, generator=g, dtype=torch.float64)
        E_a, E_b = feature_embedding(F_a, F_b, dims=16, weight=3.0)
        self.assertEqual((tuple(E_a.shape), tuple(E_b.shape)), ((60, 16), (50, 16)))
        n_a, n_b = torch.nn.functional.normalize(F_a, dim=-1), torch.nn.functional.normalize(F_b, dim=-1)
        np.testing.assert_allclose(torch.cdist(E_a, E_b).numpy(), 3.0 * torch.cdist(n_a, n_b).numpy(), atol=1e-9)
        # fewer axes: the leading ones, and the same result every time
        L_a, L_b = feature_embedding(F_a, F_b, dims=4, weight=3.0)
        self.assertEqual(tuple(L_a.shape), (60, 4))
        self.assertTrue(torch.equal(L_a, feature_embedding(F_a, F_b, dims=4, weight=3.0)[0]))
        joint = torch.cat([L_a, L_b])
        self.assertLess(float(joint.var(0).min()), float(torch.cat([E_a, E_b]).var(0).max()) + 1e-12)
        np.testing.assert_allclose(joint.var(0).numpy(), torch.cat([E_a, E_b]).var(0).sort().values[-4:].numpy(),
                                   rtol=1e-9)

    def test_appended_coordinates_join_the_search(self):
        evecs_x, mass_x, _, perm = _shape_pair(n=200, k=15)
        evecs_x = evecs_x.float()
        evecs_y = evecs_x[perm]
        inv = torch.argsort(perm)
        C_zero = torch.zeros(15, 15)  # no spectral information: the (large) coordinates decide
        g = torch.Generator().manual_seed(1)
        emb_x = 1e3 * torch.randn(200, 3, generator=g)
        self.assertTrue(torch.equal(fmap_to_p2p(C_zero, evecs_x, evecs_y, emb_a=emb_x, emb_b=emb_x[perm]), inv))
        # equal coordinates on every vertex change nothing
        const_x, const_y = torch.ones(200, 2), torch.ones(200, 2)
        C = torch.eye(15)
        self.assertTrue(torch.equal(fmap_to_p2p(C, evecs_x, evecs_y, emb_a=const_x, emb_b=const_y),
                                    fmap_to_p2p(C, evecs_x, evecs_y)))


if __name__ == "__main__":
    unittest.main()


class TestLargeMeshSearch(unittest.TestCase):
    def test_subset_search_with_descent_finds_the_exact_match_on_a_grid(self):
        import trimesh

        from fmatch_cli.fmaps.maps import greedy_descent, neighbours

        m = trimesh.creation.icosphere(subdivisions=4)
        base = torch.tensor(m.vertices, dtype=torch.float32)
        nb = neighbours(m.faces, len(base))
        self.assertEqual(nb.shape[0], len(base))
        query = base[torch.randperm(len(base))[:200]] * 1.0
        start = torch.zeros(200, dtype=torch.long)  # all start at vertex 0
        found = greedy_descent(query, base, start, nb)
        np.testing.assert_allclose(base[found].numpy(), query.numpy(), atol=1e-6)
