"""Losses: their fixed points, and the sampled estimate against the dense one."""
import unittest

import numpy as np
import torch

torch.set_num_threads(1)  # more threads than free cores spin-wait
import trimesh

from fmatch_cli.nn.losses import (bijectivity, contrastive, dense_pair_loss, orthogonality, pair_loss,
                               partial_diag, sample_shape, soft_map)
from fmatch_cli.io.mesh import validate
from fmatch_cli.nn.diffusion_net import ShapeOps
from fmatch_cli.spectral.basis import compute_spectral


def sphere_ops(k=30, subdiv=3):
    m = trimesh.creation.icosphere(subdivisions=subdiv)
    return ShapeOps.from_shape(compute_spectral(validate("sphere", m.vertices, m.faces), k))


class TestLosses(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.ops = sphere_ops()

    def _self_fmap(self, F):
        o = self.ops
        return o.evecs_trans @ soft_map(F, F) @ o.evecs

    def test_contrastive_zero_for_one_hot_large_for_constant(self):
        n = self.ops.n
        one_hot = torch.eye(n)
        c_one = contrastive(self._self_fmap(one_hot), self._self_fmap(one_hot))
        const = torch.nn.functional.normalize(torch.ones(n, 8), dim=1)
        c_const = contrastive(self._self_fmap(const), self._self_fmap(const))
        self.assertLess(float(c_one), 1e-3)
        k = self.ops.evals.shape[0]
        self.assertGreater(float(c_const), 2 * (k - 1) * 0.99)  # only the constant function survives

    def test_fmap_terms_vanish_for_identity(self):
        I = torch.eye(10)
        self.assertEqual(float(bijectivity(I, I)), 0.0)
        self.assertEqual(float(orthogonality(I, I)), 0.0)
        R, _ = torch.linalg.qr(torch.randn(10, 10))
        self.assertLess(float(orthogonality(R, R.T)), 1e-8)
        self.assertLess(float(bijectivity(R, R.T)), 1e-8)
        self.assertGreater(float(orthogonality(2 * I, I)), 1.0)

    def test_sampled_pinv_is_exact_on_the_basis(self):
        smp = sample_shape(self.ops, 200, torch.Generator().manual_seed(0))
        np.testing.assert_allclose((smp.pinv @ smp.evecs).numpy(), np.eye(30), atol=1e-3)
        full = sample_shape(self.ops, 10 ** 6)
        self.assertEqual(full.idx.numel(), self.ops.n)

    def test_leverage_sample_is_well_conditioned_where_areas_vary(self):
        """Half the sphere stretched 30x along x (vertex areas vary ~40-fold): the weighted Gram
        of a leverage sample stays well conditioned, a uniform one with mass weights does not
        (measured: 7-23 against 89-94)."""
        m = trimesh.creation.icosphere(subdivisions=4)
        v = m.vertices.copy()
        v[:, 0] = np.where(v[:, 0] > 0, 30 * v[:, 0], v[:, 0])
        o = ShapeOps.from_shape(compute_spectral(validate("stretched", v, m.faces), 60))
        g = torch.Generator().manual_seed(0)

        def cond(idx, w):
            ev = o.evecs[idx].double()
            e = torch.linalg.eigvalsh(ev.T @ (w[:, None].double() * ev))
            return float(e[-1] / e[0])

        for _ in range(3):
            smp = sample_shape(o, 300, g)
            self.assertEqual(int(torch.unique(smp.idx).numel()), 300)
            p = torch.exp(-smp.bias)                       # the draw probabilities
            self.assertTrue(bool(torch.isfinite(smp.bias).all()))
            uni = torch.randperm(o.n, generator=g)[:300]
            self.assertLess(cond(smp.idx, o.mass[smp.idx] / p), min(40.0, 0.5 * cond(uni, o.mass[uni])))
            np.testing.assert_allclose((smp.pinv @ smp.evecs).numpy(), np.eye(60), atol=1e-3)

    def test_sampled_loss_close_to_dense(self):
        torch.manual_seed(0)
        o = self.ops
        F_x = torch.nn.functional.normalize(o.evecs[:, :16] + 0.1 * torch.randn(o.n, 16), dim=1)
        F_y = torch.nn.functional.normalize(o.evecs[:, :16] + 0.1 * torch.randn(o.n, 16), dim=1)
        C = torch.eye(30) + 0.05 * torch.randn(30, 30)
        dense, _ = dense_pair_loss(F_x, F_y, C, C.T, o, o)
        g = torch.Generator().manual_seed(0)
        full, _ = pair_loss(F_x, F_y, C, C.T, sample_shape(o, 10 ** 6), sample_shape(o, 10 ** 6))
        self.assertAlmostEqual(float(full), float(dense), places=2)  # no sampling: the same loss
        est = np.mean([float(pair_loss(F_x, F_y, C, C.T, sample_shape(o, 400, g), sample_shape(o, 400, g))[0])
                       for _ in range(5)])
        self.assertLess(abs(est / float(dense) - 1), 0.15)

    def test_partial_diag(self):
        d = partial_diag(100, 0.3)
        self.assertEqual(int(d.sum()), 30)
        self.assertEqual(float(d[0]), 1.0)
        self.assertEqual(float(d[-1]), 0.0)


if __name__ == "__main__":
    unittest.main()


class TestDirichlet(unittest.TestCase):
    def test_smooth_map_has_lower_energy_than_a_scrambled_one(self):
        from fmatch_cli.nn.losses import dirichlet

        o = sphere_ops(k=10, subdiv=2)
        X = o.xyz
        ident = torch.eye(o.n)
        scrambled = ident[torch.randperm(o.n, generator=torch.Generator().manual_seed(0))]
        self.assertLess(float(dirichlet(ident, X, o.stiffness)), 0.2 * float(dirichlet(scrambled, X, o.stiffness)))

    def test_term_enters_the_loss_when_weighted(self):
        o = sphere_ops(k=10, subdiv=2)
        F = torch.nn.functional.normalize(torch.randn(o.n, 8), dim=1)
        C = torch.eye(10)
        smp = sample_shape(o, 10 ** 6)
        _, t0 = pair_loss(F, F, C, C, smp, smp, ops_x=o, ops_y=o)
        _, t1 = pair_loss(F, F, C, C, smp, smp, weights=dict(dirichlet=1.0), ops_x=o, ops_y=o)
        self.assertNotIn("dirichlet", t0)
        self.assertGreater(float(t1["dirichlet"]), 0.0)
