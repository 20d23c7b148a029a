"""Point-map / functional-map operators (fmatch_cli.fmaps.maps)."""
import os
import unittest

import numpy as np
import torch

from fmatch_cli.evaluate import geodesic_errors
from fmatch_cli.fmaps.maps import (
    candidate_pairs,
    feature_p2p,
    joint_span,
    nn_query_both,
    sinkhorn_maps,
    zoomout,
    zoomout_both,
)
from fmatch_cli.nn.diffusion_net import ShapeOps
from fmatch_cli.spectral.preprocess import load_shape

EX = os.path.join(os.path.dirname(__file__), "..", "examples", "meshes")


class TestNnQueryBoth(unittest.TestCase):
    def test_equals_brute_force_both_ways(self):
        g = torch.Generator().manual_seed(0)
        a, b = torch.randn(300, 5, generator=g), torch.randn(170, 5, generator=g)
        D = torch.cdist(a.double(), b.double())
        for chunk in (None, 7):  # one block; blocks of 7 rows of A merged into B's running minimum
            p2p_ab, p2p_ba = nn_query_both(a, b, chunk=chunk)
            self.assertTrue(torch.equal(p2p_ab, D.argmin(1)))
            self.assertTrue(torch.equal(p2p_ba, D.argmin(0)))


class TestJointSpan(unittest.TestCase):
    def test_low_rank_points_keep_products_in_fewer_dimensions(self):
        """Features of a 256-channel layer from 128 hidden channels (plus its bias) span 129
        dimensions: the points come back in 129 coordinates with the same dot products and
        distances, and the searches over them give the same maps."""
        g = torch.Generator().manual_seed(3)
        W, bias = torch.randn(12, 40, generator=g), torch.randn(40, generator=g)
        F_a, F_b = torch.randn(300, 12, generator=g) @ W + bias, torch.randn(250, 12, generator=g) @ W + bias
        U_a, U_b = joint_span(F_a, F_b)
        self.assertEqual((U_a.shape[1], U_b.shape[1]), (13, 13))
        self.assertTrue(torch.allclose(U_a @ U_b.T, F_a @ F_b.T, rtol=1e-4, atol=1e-3))
        self.assertTrue(torch.allclose(torch.cdist(U_a, U_b), torch.cdist(F_a, F_b), rtol=1e-4, atol=1e-3))
        self.assertTrue(torch.equal(nn_query_both(U_a, U_b)[1], nn_query_both(F_a, F_b)[1]))
        cosine = torch.nn.functional.normalize(F_a, dim=-1) @ torch.nn.functional.normalize(F_b, dim=-1).T
        self.assertTrue(torch.equal(feature_p2p(F_a, F_b), cosine.argmax(1)))

    def test_shipped_model_features_in_their_129_dimensions(self):
        """The shipped human model's normalised features of two example shapes: the 129
        dimensions are found above float32's rounding, and the cosine map is kept."""
        from fmatch_cli.nn.checkpoint import load_model

        model, _ = load_model("faust")
        ops = [ShapeOps.from_shape(load_shape(os.path.join(EX, f), k=200)[1])
               for f in ("human_rest_3k.obj", "human_run01_3k.obj")]
        with torch.no_grad():
            F_a, F_b = (torch.nn.functional.normalize(model.features(o), dim=-1) for o in ops)
        U_a, U_b = joint_span(F_a, F_b)
        self.assertEqual(U_a.shape[1], 129)
        self.assertTrue(torch.allclose(U_a @ U_b.T, F_a @ F_b.T, atol=1e-4))
        same = (feature_p2p(F_a, F_b) == (F_a @ F_b.T).argmax(1)).float().mean()
        self.assertGreater(float(same), 0.999)                            # ties aside

    def test_full_rank_or_no_clear_gap_left_as_is(self):
        g = torch.Generator().manual_seed(4)
        a, b = torch.randn(200, 30, generator=g), torch.randn(150, 30, generator=g)
        self.assertIs(joint_span(a, b)[0], a)                             # full rank
        scale = torch.logspace(0, -8, 30)                                  # decaying, no gap
        self.assertEqual(joint_span(a * scale, b * scale)[1].shape[1], 30)


class TestCandidatePairs(unittest.TestCase):
    def test_nearest_rows_and_every_column(self):
        g = torch.Generator().manual_seed(1)
        a, b = torch.randn(200, 6, generator=g), torch.randn(150, 6, generator=g)
        D2 = torch.cdist(a.double(), b.double()) ** 2
        rows, cols, d2 = candidate_pairs(a, b, k_nn=5, chunk=17)
        self.assertTrue(torch.allclose(d2.double(), D2[rows, cols], atol=1e-4))
        pairs = set(zip(rows.tolist(), cols.tolist()))
        self.assertEqual(len(pairs), len(rows))                       # no pair twice
        for i in range(200):                                          # each a's 5 nearest b
            self.assertTrue({(i, j) for j in D2[i].argsort()[:5].tolist()} <= pairs)
        for j in range(150):                                          # each b's nearest a
            self.assertIn((int(D2[:, j].argmin()), j), pairs)


class TestSinkhornMaps(unittest.TestCase):
    def test_matches_dense_transport_plan(self):
        """With every pair a candidate, the maps are the rows' and columns' maxima of the dense
        log-domain Sinkhorn plan."""
        g = torch.Generator().manual_seed(2)
        a, b = torch.randn(60, 3, generator=g).double(), torch.randn(50, 3, generator=g).double()
        ma, mb = torch.rand(60, generator=g).double() + 0.5, torch.rand(50, generator=g).double() + 0.5
        p2p_ab, p2p_ba = sinkhorn_maps(a, b, ma, mb, eps_scale=0.3, iters=50, k_nn=50)
        D2 = torch.cdist(a, b) ** 2
        eps = 0.3 * float(D2.min(1).values.median())
        la, lb = torch.log(ma / ma.sum()), torch.log(mb / mb.sum())
        g_ = torch.zeros(50, dtype=torch.float64)
        for _ in range(50):
            f = -torch.logsumexp(g_[None] - D2 / eps + lb[None], 1)
            g_ = -torch.logsumexp(f[:, None] - D2 / eps + la[:, None], 0)
        logP = f[:, None] + g_[None] - D2 / eps + la[:, None] + lb[None]
        self.assertTrue(torch.equal(p2p_ab, logP.argmax(1)))
        self.assertTrue(torch.equal(p2p_ba, logP.argmax(0)))

    def test_spreads_where_nearest_neighbours_pile_up(self):
        """A = 0, 1, 2, ..., B = A + 0.6: nearest neighbours send a_0 and a_1 to b_0 and nothing
        to the last b; the plan with equal areas pairs a_i with b_i both ways."""
        a = torch.arange(8, dtype=torch.float64)[:, None]
        b = a + 0.6
        self.assertEqual(int(nn_query_both(a, b)[0][1]), 0)
        m = torch.ones(8, dtype=torch.float64)
        p2p_ab, p2p_ba = sinkhorn_maps(a, b, m, m, eps_scale=0.3, iters=200, k_nn=4)
        self.assertTrue(torch.equal(p2p_ab, torch.arange(8)))
        self.assertTrue(torch.equal(p2p_ba, torch.arange(8)))


class TestZoomoutBoth(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        _, shape, _ = load_shape(os.path.join(EX, "human_rest_3k.obj"), k=60)
        cls.ops, cls.faces = ShapeOps.from_shape(shape), shape.faces
        ident = np.arange(shape.vertices.shape[0])
        cls.err = lambda self, p: geodesic_errors(shape.vertices, shape.faces, p.numpy(), ident, ident).mean() * 100

    def run_both(self, p2p_ab, p2p_ba, **kw):
        o = self.ops
        return zoomout_both(p2p_ab, p2p_ba, o.evecs, o.evecs, o.evecs_trans, o.evecs_trans, 20, 60, step=20, **kw)

    def scrambled_maps(self):
        """Two identity maps with a third of their vertices each sent to random vertices."""
        n, g = self.ops.n, torch.Generator().manual_seed(0)
        maps = []
        for _ in range(2):
            p2p = torch.arange(n)
            bad = torch.randperm(n, generator=g)[: n // 3]
            p2p[bad] = torch.randint(0, n, (len(bad),), generator=g)
            maps.append(p2p)
        return maps

    def test_identity_is_a_fixed_point(self):
        """Up to the float32 search's ties between neighbouring vertices (measured 0.008)."""
        ident = torch.arange(self.ops.n)
        p2p_ab, p2p_ba, C_ba = self.run_both(ident, ident)
        self.assertLess(self.err(p2p_ab), 0.05)
        self.assertLess(self.err(p2p_ba), 0.05)
        self.assertEqual(tuple(C_ba.shape), (60, 60))
        self.assertLess(float((C_ba - torch.eye(60, dtype=C_ba.dtype)).abs().max()), 1e-3)

    def test_repairs_scrambled_maps_at_least_as_well_as_one_way(self):
        """A shape onto itself, a third of each map's vertices sent to random vertices: both ways
        together come closer to the identity than ZoomOut on A -> B alone; over a subset of the
        targets with descent over the edges, nearly as much."""
        n = self.ops.n
        maps = self.scrambled_maps()
        o = self.ops
        one_way = zoomout(o.evecs_trans[:20] @ o.evecs[maps[0], :20], o.evecs, o.evecs, o.evecs_trans, 60, step=20)[0]
        p2p_ab, p2p_ba, _ = self.run_both(*maps)
        sub_ab, sub_ba, _ = self.run_both(*maps, faces_a=self.faces, faces_b=self.faces, max_targets=n // 2)
        # measured: scrambled 26.1, one way 4.58, both ways 1.81 / 1.46, over half the targets 1.89 / 1.49
        self.assertLess(self.err(p2p_ab), 0.9 * self.err(one_way))
        self.assertLess(self.err(p2p_ba), 0.2 * self.err(maps[1]))
        self.assertLess(self.err(sub_ab), self.err(p2p_ab) + 0.5)
        self.assertLess(self.err(sub_ba), self.err(p2p_ba) + 0.5)

    def test_transport_plan_ending(self):
        """Ending with the transport plan (vertex areas as marginals) keeps the identity and
        repairs the scrambled maps better than ending with nearest neighbours."""
        o = self.ops
        ident = torch.arange(o.n)
        p2p_ab, p2p_ba, _ = self.run_both(ident, ident, mass_a=o.mass, mass_b=o.mass)
        self.assertLess(self.err(p2p_ab), 0.05)
        self.assertLess(self.err(p2p_ba), 0.05)
        maps = self.scrambled_maps()
        near_ab, near_ba, _ = self.run_both(*maps)
        plan_ab, plan_ba, _ = self.run_both(*maps, mass_a=o.mass, mass_b=o.mass)
        # measured: identity 0.008 / 0.008; nearest 1.81 / 1.46, plan 1.27 / 1.21
        self.assertLess(self.err(plan_ab), 0.9 * self.err(near_ab))
        self.assertLess(self.err(plan_ba), 0.9 * self.err(near_ba))

    def test_transport_plan_at_every_size(self):
        """Sinkhorn ZoomOut (the plan's maps at every size) keeps the identity and repairs the
        scrambled maps about as well as the plan at the end only (random errors; its gain is on
        maps between two poses, test_axiomatic)."""
        o = self.ops
        ident = torch.arange(o.n)
        every = dict(mass_a=o.mass, mass_b=o.mass, transport_every=True)
        p2p_ab, p2p_ba, _ = self.run_both(ident, ident, **every)
        self.assertLess(self.err(p2p_ab), 0.05)
        self.assertLess(self.err(p2p_ba), 0.05)
        maps = self.scrambled_maps()
        end_ab, end_ba, _ = self.run_both(*maps, mass_a=o.mass, mass_b=o.mass)
        all_ab, all_ba, _ = self.run_both(*maps, **every)
        # measured: scrambled 26.1; plan at the end 1.27 / 1.21, at every size 1.33 / 1.26
        self.assertLess(self.err(all_ab), 1.1 * self.err(end_ab))
        self.assertLess(self.err(all_ba), 1.1 * self.err(end_ba))
        self.assertFalse(torch.equal(all_ab, end_ab))


if __name__ == "__main__":
    unittest.main()
