"""anchors.py: the edge graph, the placed piece, the map by distances to anchors, the points a
map keeps consistent, the anchored map and the geodesic distortion, on a bumpy tube bent at its
middle (a limb in another pose)."""
import unittest

import numpy as np
from scipy.sparse.csgraph import dijkstra


from fmatch_cli.geometry.graphs import edge_graph
from fmatch_cli.matching.anchors import (anchored_map, by_distances, consistent_points, distortion_of,
                                         geodesic_distortion, placed_piece, sample_count, spread_map)
from fmatch_cli.geometry.sampling import farthest_points
from fmatch_cli.geometry.rigid import map_starts, register_part, turn_starts
from fmatch_cli.settings import DEFAULTS


def bumpy_tube(nx=48, nt=20, length=4.0):
    """(vertices, faces): an open tube along x, radius 0.5 with two bumps (no symmetry)."""
    x, th = np.meshgrid(np.linspace(0, length, nx), np.linspace(0, 2 * np.pi, nt, endpoint=False), indexing="ij")
    r = 0.5 * (1 + 0.5 * np.exp(-(x - 0.8) ** 2 / 0.08 - (1 - np.cos(th - 1.0)) / 0.3)
               + 0.4 * np.exp(-(x - 3.1) ** 2 / 0.08 - (1 - np.cos(th - 4.0)) / 0.3))
    v = np.stack([x, r * np.cos(th), r * np.sin(th)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(nt), indexing="ij")
    a, b = i * nt + j, i * nt + (j + 1) % nt
    c, d = a + nt, b + nt
    faces = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    return v, faces


def bent(v, at=2.0, degrees=50.0, plane=(0, 1)):
    """v with every point beyond x = at turned in the plane of the axes `plane` (by default about
    the z axis) through (at, 0, 0): a tube bent at a joint, a plate folded along a line (an
    isometry on either side of it)."""
    a, (i, j) = np.radians(degrees), plane
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = np.cos(a), -np.sin(a), np.sin(a), np.cos(a)
    out = v.copy()
    far = v[:, 0] > at
    out[far] = (v[far] - [at, 0, 0]) @ R.T + [at, 0, 0]
    return out


class TestEdgeGraph(unittest.TestCase):
    def test_mesh_edges_and_point_cloud_neighbours(self):
        v, f = bumpy_tube(8, 6)
        G = edge_graph(v, f)
        self.assertEqual((G != G.T).nnz, 0)
        i, j = G.nonzero()
        np.testing.assert_allclose(G[i, j].A1, np.linalg.norm(v[i] - v[j], axis=1))
        self.assertEqual(G.nnz, 2 * (3 * len(f) // 2 + 6))  # each inner edge in two faces, the rims in one
        C = edge_graph(v, np.zeros((0, 3), int))
        self.assertEqual((C != C.T).nnz, 0)
        self.assertGreaterEqual(C.getnnz(axis=1).min(), 8)


class TestAnchoredMap(unittest.TestCase):
    def setUp(self):
        self.v_b, self.f = bumpy_tube()
        turn = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))[0]
        turn *= np.sign(np.linalg.det(turn))
        self.v_a = bent(self.v_b) @ turn.T + [0.5, -1.0, 2.0]  # the same tube bent, turned and moved
        self.G_a, self.G_b = edge_graph(self.v_a, self.f), edge_graph(self.v_b, self.f)

    def fit(self):
        p2p = np.random.default_rng(0).integers(len(self.v_b), size=len(self.v_a))  # a useless map
        starts = dict(map_starts(self.v_a, self.v_b, p2p), **turn_starts(self.v_a, self.v_b, p2p))
        return register_part(self.v_a, self.v_b, starts, keep=0.5, share=0.4)

    def test_a_bent_tube_is_matched_by_its_placed_half(self):
        fit = self.fit()
        piece = placed_piece(fit, self.G_a)
        self.assertGreater(len(piece), 0.3 * len(self.v_a))  # about one side of the joint
        self.assertLess(len(piece), 0.8 * len(self.v_a))
        self.assertGreater((fit.nearest[piece] == piece).mean(), 0.85)  # the piece lies on its own place
        p2p, info = anchored_map(self.v_a, fit, self.G_a, self.G_b)
        self.assertEqual(info["anchors"], 16)
        err = np.linalg.norm(self.v_b[p2p] - self.v_b, axis=1)
        self.assertLess(np.median(err), 0.05)  # the tube's vertex spacing is about 0.09
        self.assertLess(err.mean(), 0.15)
        # beyond the piece the rigid motion alone sends points to the wrong place
        off = np.setdiff1d(np.arange(len(self.v_a)), piece)
        rigid_err = np.linalg.norm(self.v_b[fit.nearest[off]] - self.v_b[off], axis=1)
        self.assertLess(err[off].mean(), 0.3 * rigid_err.mean())

    def test_anchors_spread_over_all_of_a_match_the_far_end_better(self):
        fit = self.fit()
        piece = placed_piece(fit, self.G_a)
        one, _ = anchored_map(self.v_a, fit, self.G_a, self.G_b)
        two, anchors = spread_map(self.v_a, one, self.G_a, self.G_b, keep=piece)
        self.assertEqual(anchors, 32)
        np.testing.assert_array_equal(two[piece], one[piece])
        err = [np.linalg.norm(self.v_b[p] - self.v_b, axis=1).mean() for p in (one, two)]
        self.assertLess(err[1], 0.75 * err[0])  # measured: 0.12 -> 0.05
        self.assertEqual(spread_map(self.v_a, one, self.G_a, self.G_b, spread=0), (one, 0))

    def test_by_distances_from_exact_anchors_is_the_isometry(self):
        anchors = farthest_points(self.v_a, 16)
        p2p = by_distances(self.G_a, self.G_b, anchors, anchors)
        err = np.linalg.norm(self.v_b[p2p] - self.v_b, axis=1)
        self.assertLess(np.median(err), 0.05)  # the tube's vertex spacing is about 0.09

    def test_consistent_points_leave_out_the_wrong_matches(self):
        rng = np.random.default_rng(2)
        p2p = np.arange(len(self.v_a))
        wrong = rng.random(len(p2p)) < 0.3
        p2p[wrong] = rng.integers(len(self.v_b), size=int(wrong.sum()))  # 30% sent anywhere
        off = np.linalg.norm(self.v_b[p2p] - self.v_b, axis=1) > 0.3    # over 3 spacings from their place
        agree = consistent_points(self.v_a, self.G_a, self.G_b, p2p, samples=120)
        self.assertGreater(len(agree), 0.5 * 120 * 0.7)  # most of the right ones
        self.assertEqual(off[agree].sum(), 0)

    def test_fewer_points_are_tested_on_large_shapes(self):
        self.assertEqual(sample_count(9400, 10000), DEFAULTS.partial.consistency_samples)  # SHREC'16's largest pair
        self.assertLess(sample_count(50_000, 50_000), DEFAULTS.partial.consistency_samples)
        self.assertEqual(sample_count(100_000, 200_000), 0)  # too large: the second pass is skipped

    def test_distortion_is_small_for_the_map_and_large_for_a_shuffle(self):
        sources = farthest_points(self.v_a, 24, seed=1)
        D_a = dijkstra(self.G_a, indices=sources)
        exact = geodesic_distortion(D_a, self.G_b, np.arange(len(self.v_a)), sources)
        shuffled = geodesic_distortion(D_a, self.G_b, np.random.default_rng(0).permutation(len(self.v_a)), sources)
        self.assertLess(exact, 0.05)  # graph distances across the bend change a little
        self.assertGreater(shuffled, 0.5)

    def test_distortion_of_reads_every_map_from_the_same_sources(self):
        sources = farthest_points(self.v_a, DEFAULTS.partial.distortion_sources, seed=1)
        D_a = dijkstra(self.G_a, indices=sources)
        distortion_ab = distortion_of(self.v_a, self.G_a, self.G_b)
        for p2p in (np.arange(len(self.v_a)), np.random.default_rng(1).permutation(len(self.v_a))):
            self.assertEqual(distortion_ab(p2p), geodesic_distortion(D_a, self.G_b, p2p, sources))


if __name__ == "__main__":
    unittest.main()
