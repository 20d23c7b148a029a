"""Point-map / functional-map operators (fmatch_cli.maps)."""
import os
import unittest

import numpy as np
import torch

from fmatch_cli.evaluate import geodesic_errors
from fmatch_cli.maps import nn_query_both, zoomout, zoomout_both
from fmatch_cli.nn.diffusion_net import ShapeOps
from fmatch_cli.preprocess import load_shape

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
        n, g = self.ops.n, torch.Generator().manual_seed(0)
        maps = []
        for _ in range(2):
            p2p = torch.arange(n)
            bad = torch.randperm(n, generator=g)[: n // 3]
            p2p[bad] = torch.randint(0, n, (len(bad),), generator=g)
            maps.append(p2p)
        o = self.ops
        one_way = zoomout(o.evecs_trans[:20] @ o.evecs[maps[0], :20], o.evecs, o.evecs, o.evecs_trans, 60, step=20)[0]
        p2p_ab, p2p_ba, _ = self.run_both(*maps)
        sub_ab, sub_ba, _ = self.run_both(*maps, faces_a=self.faces, faces_b=self.faces, max_targets=n // 2)
        # measured: scrambled 26.1, one way 4.58, both ways 1.81 / 1.46, over half the targets 1.89 / 1.49
        self.assertLess(self.err(p2p_ab), 0.9 * self.err(one_way))
        self.assertLess(self.err(p2p_ba), 0.2 * self.err(maps[1]))
        self.assertLess(self.err(sub_ab), self.err(p2p_ab) + 0.5)
        self.assertLess(self.err(sub_ba), self.err(p2p_ba) + 0.5)


if __name__ == "__main__":
    unittest.main()
