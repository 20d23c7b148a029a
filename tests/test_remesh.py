"""Remeshings: each is one closed, edge-manifold piece of the same surface, wound as the input,
with the vertex count it promises, and the same for the same seed."""
import unittest

import numpy as np
import trimesh

from fmatch_cli.errors import InputError
from fmatch_cli.train import remesh
from fmatch_cli.geometry.orientation import enclosed_volume
from fmatch_cli.io.mesh import components, face_areas, unique_edges


def bumpy():
    """A closed sphere with bumps (642 vertices, 1280 faces), not symmetric, wound outward."""
    s = trimesh.creation.icosphere(subdivisions=3)
    v = s.vertices * np.array([1.3, 0.9, 1.0]) + 0.1 * np.sin(3 * s.vertices[:, [1, 2, 0]])
    return v, np.asarray(s.faces, np.int64)


def edges_along(v, f, axis) -> float:
    """Mean |edge . axis| over the mean edge length."""
    e = v[f[:, [1, 2, 0]]] - v[f]
    return float(np.abs(e @ axis).mean() / np.linalg.norm(e, axis=2).mean())


class TestRemesh(unittest.TestCase):
    def setUp(self):
        self.v, self.f = bumpy()
        self.area = face_areas(self.v, self.f).sum()

    def assertClosedPiece(self, v, f, inward=False):
        """One closed, edge-manifold piece, every face wound the input's way round."""
        edges, counts = unique_edges(f, len(v))
        self.assertTrue((counts == 2).all())
        directed = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
        self.assertEqual(len(np.unique(directed, axis=0)), len(directed))  # each edge crossed both ways
        self.assertEqual(components(len(v), edges)[0], 1)
        self.assertEqual(len(np.unique(f)), len(v))
        self.assertTrue((face_areas(v, f) > 0).all())
        self.assertEqual(enclosed_volume(v, f) < 0, inward)

    def test_decimate_keeps_the_share_of_faces(self):
        v, f = remesh.decimate(self.v, self.f, 0.4)
        self.assertEqual(len(f), 512)
        self.assertAlmostEqual(len(v), 258, delta=2)  # Euler: a sphere has v = f / 2 + 2
        self.assertClosedPiece(v, f)
        self.assertAlmostEqual(face_areas(v, f).sum() / self.area, 1.0, delta=0.05)
        v2, f2 = remesh.decimate(self.v, self.f, 0.4)
        self.assertTrue(np.array_equal(v, v2) and np.array_equal(f, f2))
        self.assertClosedPiece(*remesh.decimate(self.v, self.f[:, ::-1], 0.4), inward=True)
        with self.assertRaises(InputError):
            remesh.decimate(self.v, self.f, 1.0)

    def test_subdivide_splits_every_face_in_four(self):
        v, f = remesh.subdivide(self.v, self.f)
        self.assertEqual((len(v), len(f)), (642 + 1920, 4 * 1280))  # a vertex per edge
        self.assertClosedPiece(v, f)
        self.assertTrue(np.array_equal(v[:642], self.v))
        self.assertAlmostEqual(face_areas(v, f).sum(), self.area, places=9)  # the same surface
        self.assertClosedPiece(*remesh.subdivide(self.v, self.f[:, ::-1]), inward=True)

    def test_anisotropic_triangles_are_short_along_the_axis(self):
        v, f = remesh.anisotropic(self.v, self.f, np.random.default_rng(3), ratio=0.5)
        self.assertEqual(len(f), 640)
        self.assertClosedPiece(v, f)
        axis = np.random.default_rng(3).normal(size=3)  # the axis it drew
        axis /= np.linalg.norm(axis)
        plain = remesh.decimate(self.v, self.f, 0.5)
        self.assertLess(edges_along(v, f, axis), 0.8 * edges_along(*plain, axis))
        again = remesh.anisotropic(self.v, self.f, np.random.default_rng(3), ratio=0.5)
        self.assertTrue(np.array_equal(v, again[0]) and np.array_equal(f, again[1]))
        self.assertFalse(np.array_equal(v, remesh.anisotropic(self.v, self.f, np.random.default_rng(4))[0]))
        self.assertClosedPiece(*remesh.anisotropic(self.v, self.f[:, ::-1], np.random.default_rng(3)), inward=True)

    def test_density_is_four_times_higher_on_one_side(self):
        rng = np.random.default_rng(5)
        v, f = remesh.density(self.v, self.f, rng, share=(0.5, 0.5))
        self.assertClosedPiece(v, f)
        self.assertAlmostEqual(face_areas(v, f).sum(), self.area, places=9)
        # the faces split in four: about half of 1280 (red), plus a band of halved ones (green)
        self.assertGreater(len(f), 1280 + 3 * 600)
        self.assertLess(len(f), 1280 + 3 * 700 + 200)
        normal = np.random.default_rng(5).normal(size=3)  # the plane it drew
        height = v[f].mean(axis=1) @ normal
        small = face_areas(v, f) < np.median(face_areas(self.v, self.f)) / 2
        self.assertGreater(np.corrcoef(height, small)[0, 1], 0.7)  # the small faces lie on one side
        again = remesh.density(self.v, self.f, np.random.default_rng(5), share=(0.5, 0.5))
        self.assertTrue(np.array_equal(f, again[1]))
        self.assertClosedPiece(*remesh.density(self.v, self.f[:, ::-1], rng), inward=True)

    def test_noise_moves_vertices_by_sd_times_sqrt_area(self):
        v, f = remesh.noise(self.v, self.f, np.random.default_rng(0), sd=0.002)
        self.assertTrue(np.array_equal(f, self.f))
        self.assertAlmostEqual((v - self.v).std() / np.sqrt(self.area), 0.002, delta=0.0002)
        self.assertClosedPiece(v, f)
        self.assertTrue(np.array_equal(v, remesh.noise(self.v, self.f, np.random.default_rng(0), sd=0.002)[0]))

    def test_remade_lands_within_the_targets_every_way(self):
        ways = set()
        for seed in range(25):
            v, f, way = remesh.remade(self.v, self.f, np.random.default_rng(seed), targets=(400, 2500))
            ways.add(way)
            self.assertGreater(len(v), 0.8 * 400, way)
            self.assertLess(len(v), 1.25 * 2500, way)
            self.assertClosedPiece(v, f)
        self.assertEqual(ways, {"decimate", "anisotropic", "subdivide", "density", "noise"})
        a, b = (remesh.remade(self.v, self.f, np.random.default_rng(7), targets=(400, 2500)) for _ in range(2))
        self.assertTrue(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2])
        # targets below what a subdivision, a density split or noise reach: only decimations are drawn
        coarse = [remesh.remade(self.v, self.f, np.random.default_rng(s), targets=(70, 150)) for s in range(12)]
        self.assertEqual({w for _, _, w in coarse}, {"decimate", "anisotropic"})
        self.assertTrue(all(60 < len(v) < 160 for v, _, _ in coarse))
        with self.assertRaises(InputError):
            remesh.remade(self.v, self.f, np.random.default_rng(0), targets=(10 ** 5, 10 ** 6))

    def test_broken_results_are_refused(self):
        flipped = self.f.copy()
        flipped[0] = flipped[0, ::-1]
        two = np.vstack([self.f, self.f + len(self.v)])
        cases = [((self.v, flipped), "wound inconsistently"), ((self.v, self.f[1:]), "opened"),
                 ((np.vstack([self.v, self.v + 5]), two), "fell apart"),
                 ((self.v, self.f[:, ::-1]), "inside out")]
        for (v, f), message in cases:
            with self.assertRaisesRegex(InputError, message):
                remesh._checked(self.v, self.f, v, f, "test")


if __name__ == "__main__":
    unittest.main()
