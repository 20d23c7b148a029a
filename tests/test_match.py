"""fmatch match: single pairs, both directions, formats, batch mode, the shipped model."""
import os
import subprocess
import sys
import tempfile
import unittest

import numpy as np
import pytest
import torch
import trimesh

torch.set_num_threads(1)  # more threads than free cores spin-wait

from fmatch_cli.nn.checkpoint import SHIPPED, SHIPPED_DIR  # noqa: E402
from fmatch_cli.evaluate import geodesic_errors  # noqa: E402
from fmatch_cli.matching import Matcher  # noqa: E402
from fmatch_cli.settings import DEFAULTS  # noqa: E402
from fmatch_cli.io.mesh import load_mesh  # noqa: E402
from fmatch_cli.geometry.rigid import random_rotation  # noqa: E402
from fmatch_cli.train.trainer import Trainer  # noqa: E402

from test_anchors import bent  # noqa: E402
from test_train import small_cfg, write_spheres  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
EX = os.path.join(HERE, "..", "examples", "meshes")
REST, RUN = os.path.join(EX, "human_rest_3k.obj"), os.path.join(EX, "human_run01_3k.obj")


def fmatch(*args):
    return subprocess.run([sys.executable, "-m", "fmatch_cli.cli", *args], capture_output=True, text=True)


class TestMatchMechanics(unittest.TestCase):
    """Formats, directions and batch behaviour, with a tiny model trained on spheres."""

    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        d = cls.tmp.name
        cls.files = write_spheres(d)
        cls.cache = os.path.join(d, "cache")
        cls.model = os.path.join(d, "tiny.pt")
        Trainer(cls.files, small_cfg(5), cls.model, cache_dir=cls.cache, log=lambda *a: None).run()

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def run_match(self, *extra):
        return fmatch("match", *extra, "--model", self.model, "--cache-dir", self.cache, "-q")

    def test_txt_and_npy_agree_and_both_directions(self):
        d = self.tmp.name
        a, b = self.files[0], self.files[1]
        r = self.run_match(a, b, "-o", os.path.join(d, "m.txt"), "--tta", "0", "--write-ba",
                           "--fmap", os.path.join(d, "C.npy"))
        self.assertEqual(r.returncode, 0, r.stderr)
        r = self.run_match(a, b, "-o", os.path.join(d, "m.npy"), "--tta", "0", "--json")
        self.assertEqual(r.returncode, 0, r.stderr)
        self.assertIn('"vertices_a"', r.stdout)
        txt = np.loadtxt(os.path.join(d, "m.txt"), dtype=np.int64)
        npy = np.load(os.path.join(d, "m.npy"), allow_pickle=False)
        self.assertEqual(npy.dtype, np.int64)
        np.testing.assert_array_equal(txt, npy)
        n_a, n_b = load_mesh(a).n_original, load_mesh(b).n_original
        self.assertEqual(txt.shape, (n_a,))
        self.assertTrue((txt >= 0).all() and (txt < n_b).all())
        ba = np.loadtxt(os.path.join(d, "m_ba.txt"), dtype=np.int64)
        self.assertEqual(ba.shape, (n_b,))
        C = np.load(os.path.join(d, "C.npy"))
        self.assertEqual(C.shape, (30, 30))

    def test_refinement_runs_both_ways_except_for_partial_or_large_shapes(self):
        """Full shapes: both ways, ending with the transport plan unless sinkhorn=False, and --both
        reuses that B -> A map; a partial A, a shape over MAX_TARGETS (lowered here) and
        bijective=False: one way."""
        from unittest import mock

        a, b = self.files[0], self.files[1]  # closed, s0 with 13% less area: full shapes
        m = Matcher(self.model, tta=0, cache_dir=self.cache)
        res = m.match(a, b, both=True)
        self.assertTrue(res.info["bijective"])
        self.assertTrue(res.info["sinkhorn"])
        self.assertEqual(res.p2p_ba.shape, (load_mesh(b).n_original,))
        self.assertFalse(m.match(a, b, partial=True).info["bijective"])
        small = Matcher(self.model, tta=0, cache_dir=self.cache, settings=DEFAULTS.replace(**{"refine.max_targets": 100}))
        self.assertFalse(small.match(a, b).info["bijective"])
        one_way = Matcher(self.model, tta=0, cache_dir=self.cache,
                          settings=DEFAULTS.replace(**{"refine.both_ways": False})).match(a, b, both=True)
        self.assertFalse(one_way.info["bijective"])
        self.assertFalse(one_way.info["sinkhorn"])
        self.assertEqual(one_way.p2p_ba.shape, res.p2p_ba.shape)
        nearest = Matcher(self.model, tta=0, cache_dir=self.cache,
                          settings=DEFAULTS.replace(**{"refine.transport": False})).match(a, b)
        self.assertTrue(nearest.info["bijective"])
        self.assertFalse(nearest.info["sinkhorn"])

    def test_partial_means_less_area_and_an_open_surface(self):
        from fmatch_cli.matching.partial import looks_partial, mesh_area

        closed = load_mesh(self.files[0])
        cut = trimesh.Trimesh(closed.vertices, closed.faces, process=False)
        keep = cut.vertices[cut.faces].mean(1)[:, 2] < 0.3  # faces below a plane: an open cap removed
        path = os.path.join(self.tmp.name, "cut.obj")
        trimesh.Trimesh(cut.vertices, cut.faces[keep]).export(path)
        open_a = load_mesh(path)
        ratio = mesh_area(open_a) / mesh_area(closed)
        self.assertLess(ratio, 0.9)
        self.assertTrue(looks_partial(open_a, ratio))
        self.assertFalse(looks_partial(open_a, 0.95))
        self.assertFalse(looks_partial(closed, 0.5))  # closed: another scale, not a part
        # a scan's small holes (the 1-rings of 3 vertices) leave it whole: another scale, not a part
        ring = np.isin(closed.faces, [0, 200, 400]).any(1)
        holed = os.path.join(self.tmp.name, "holed.obj")
        trimesh.Trimesh(closed.vertices, closed.faces[~ring]).export(holed)
        small = load_mesh(holed)
        self.assertTrue(small.open_surface)
        self.assertLess(small.longest_boundary, 0.35)
        self.assertGreater(open_a.longest_boundary, 0.35)
        self.assertFalse(looks_partial(small, 0.5))
        self.assertTrue(looks_partial(small, 0.5, min_boundary=0.0))  # any boundary, as partial.min_boundary=0
        res = Matcher(self.model, tta=0, cache_dir=self.cache).match(path, self.files[0])
        self.assertTrue(res.info["partial"])
        # the region of B it covers: found for a partial A, written with --coverage
        n_b = load_mesh(self.files[0]).n_original
        self.assertEqual(res.coverage_b.shape, (n_b,))
        self.assertAlmostEqual(res.info["coverage"]["area_fraction"], ratio, delta=0.05)
        self.assertIsNone(Matcher(self.model, tta=0, cache_dir=self.cache).match(
            self.files[1], self.files[0]).coverage_b)
        out, cov = os.path.join(self.tmp.name, "p.txt"), os.path.join(self.tmp.name, "cov.npy")
        r = self.run_match(path, self.files[0], "-o", out, "--tta", "0", "--coverage", cov, "--json")
        self.assertEqual(r.returncode, 0, r.stderr)
        mask = np.load(cov, allow_pickle=False)
        self.assertEqual(mask.shape, (n_b,))
        self.assertTrue(set(np.unique(mask)) <= {0, 1})
        self.assertEqual(int(mask.sum()), __import__("json").loads(r.stdout)["coverage"]["vertices"])
        r = self.run_match(path, self.files[0], "-o", out, "--coverage", os.path.join(self.tmp.name, "c.ply"))
        self.assertEqual(r.returncode, 2)

    def test_point_cloud_area_makes_half_a_body_partial(self):
        """A point cloud's area is its point-cloud Laplacian's mass: half of the sphere's points
        matched to the full mesh is a partial shape, all of them is not (by vertex count, the
        stand-in used before, neither was: 321 and 642 'area' against 12.6)."""
        from conftest import write_mesh
        from fmatch_cli.matching.partial import mesh_area

        closed = load_mesh(self.files[0])
        v = closed.vertices
        half = write_mesh(os.path.join(self.tmp.name, "half_points.ply"), v[v[:, 2] < 0])
        full = write_mesh(os.path.join(self.tmp.name, "all_points.ply"), v)
        area = mesh_area(closed)
        self.assertAlmostEqual(mesh_area(load_mesh(full)) / area, 1.0, delta=0.05)
        self.assertLess(mesh_area(load_mesh(half)) / area, 0.6)
        m = Matcher(self.model, tta=0, cache_dir=self.cache)
        self.assertTrue(m.match(half, self.files[0]).info["partial"])
        self.assertFalse(m.match(full, self.files[0]).info["partial"])

    def test_batch_applies_partial_full_json_and_write_ba(self):
        """--partial/--full and --write-ba reach every pair of a batch, --json summarises it;
        --fmap (one file) is refused there, batch options in single-pair mode too."""
        import json

        from conftest import run_cli

        d = tempfile.mkdtemp(dir=self.tmp.name)
        a, b, c = self.files
        pairs = os.path.join(d, "pairs.txt")
        with open(pairs, "w") as fh:
            fh.write(f"{a} {b}\n{b} {c}\n")
        opts = ("--model", self.model, "--cache-dir", self.cache, "--tta", "0", "-q")
        single = {}
        for flag in ("--partial", "--full"):
            out = os.path.join(d, f"single{flag}.txt")
            code, _, err = run_cli("match", a, b, "-o", out, flag, *opts)
            self.assertEqual(code, 0, err)
            single[flag] = np.loadtxt(out, dtype=np.int64)
        self.assertFalse(np.array_equal(single["--partial"], single["--full"]))  # the option changes the map
        for flag in ("--partial", "--full"):
            out_dir = os.path.join(d, "batch" + flag)
            code, out, err = run_cli("match", "--pairs", pairs, "--out-dir", out_dir, flag, "--write-ba", "--json",
                                     *opts)
            self.assertEqual(code, 0, err)
            summary = json.loads(out)
            self.assertEqual((summary["pairs"], summary["matched"], summary["failed"]), (2, 2, []))
            self.assertEqual(summary["partial"], flag == "--partial")
            names = sorted(os.path.basename(p) for p in summary["outputs"])
            self.assertEqual(names, ["s0__s1.txt", "s1__s0.txt", "s1__s2.txt", "s2__s1.txt"])
            self.assertEqual(sorted(os.listdir(out_dir)), names)
            np.testing.assert_array_equal(np.loadtxt(os.path.join(out_dir, "s0__s1.txt"), dtype=np.int64),
                                          single[flag])
        code, _, err = run_cli("match", "--pairs", pairs, "--out-dir", d, "--fmap", os.path.join(d, "C.npy"), *opts)
        self.assertEqual(code, 2)
        self.assertIn("--fmap", err)
        code, _, err = run_cli("match", a, b, "-o", os.path.join(d, "x.txt"), "--out-dir", d, "--jobs", "2", *opts)
        self.assertEqual(code, 2)
        self.assertIn("--out-dir, --jobs: batch options", err)
        self.assertFalse(os.path.exists(os.path.join(d, "x.txt")))

    def test_batch_refuses_outputs_whose_names_collide(self):
        import shutil

        from conftest import run_cli

        d = tempfile.mkdtemp(dir=self.tmp.name)
        for sub in ("one", "two"):
            os.makedirs(os.path.join(d, sub))
            shutil.copy(self.files[0], os.path.join(d, sub, "x.obj"))
        pairs = os.path.join(d, "pairs.txt")
        with open(pairs, "w") as fh:
            fh.write(f"one/x.obj {self.files[1]}\ntwo/x.obj {self.files[1]}\n{self.files[1]} {self.files[2]}\n"
                     f"{self.files[1]} {self.files[2]}\n")
        out = os.path.join(d, "out")
        code, _, err = run_cli("match", "--pairs", pairs, "--out-dir", out, "--model", self.model,
                               "--cache-dir", self.cache, "--tta", "0", "-q")
        self.assertEqual(code, 3, err)
        self.assertIn("pairs 1 and 2 would both write x__s1.txt", err)
        self.assertEqual(len(err.strip().splitlines()), 1)
        self.assertFalse(os.path.exists(out))
        from fmatch_cli.matching.batch import batch_jobs

        jobs = batch_jobs([(self.files[1], self.files[2])] * 2, out)  # the same pair twice: matched once
        self.assertEqual(len(jobs), 1)

    def test_deprecated_both_still_writes_b_to_a(self):
        from conftest import run_cli

        d = tempfile.mkdtemp(dir=self.tmp.name)
        out = os.path.join(d, "m.txt")
        code, _, err = run_cli("match", self.files[0], self.files[1], "-o", out, "--both", "--model", self.model,
                               "--cache-dir", self.cache, "--tta", "0")
        self.assertEqual(code, 0, err)
        self.assertIn("--both is deprecated; use --write-ba", err)
        self.assertTrue(os.path.exists(os.path.join(d, "m_ba.txt")))

    def test_tta_changes_nothing_on_disk_and_runs(self):
        m = Matcher(self.model, tta=2, cache_dir=self.cache)
        before = {k: v.clone() for k, v in m.model.state_dict().items()}
        res = m.match(self.files[0], self.files[1])
        self.assertEqual(res.info["tta_steps"], 2)
        for k, v in m.model.state_dict().items():  # the next pair starts from the trained weights
            self.assertTrue(torch.equal(before[k], v), k)

    def test_tta_last_scope_equals_the_full_computation(self):
        """The projected fast path of scope 'last' takes the same Adam steps as adapting the
        output layer and solver on full features."""
        import copy

        from fmatch_cli.nn.checkpoint import load_model
        from fmatch_cli.nn.losses import pair_loss, sample_shape
        from fmatch_cli.matching.tta import _adam_step, test_time_adapt
        from fmatch_cli.nn.diffusion_net import ShapeOps
        from fmatch_cli.spectral.preprocess import load_shape

        model, cfg = load_model(self.model)
        ops = [ShapeOps.from_shape(load_shape(f, int(cfg["k"]), self.cache)[1]) for f in self.files[:2]]
        fast, (F_a_fast, F_b_fast) = test_time_adapt(model, ops[0], ops[1], 4, sample=200, scope="last")
        ref = copy.deepcopy(model).train()
        net = ref.net
        with torch.no_grad():
            hid = [net.trunk(o, len(net.blocks)) for o in ops]
        params = list(net.last.parameters()) + list(ref.solver.parameters())
        opt, gen = torch.optim.Adam(params, lr=1e-3), torch.Generator().manual_seed(0)
        for _ in range(4):
            F_a, F_b = net.last(hid[0]), net.last(hid[1])
            C_ab, C_ba = ref.fmaps(F_a, F_b, ops[0], ops[1])
            loss, _ = pair_loss(F_b, F_a, C_ba, C_ab, sample_shape(ops[1], 200, gen), sample_shape(ops[0], 200, gen))
            _adam_step(opt, loss, params)
        for (name, a), b in zip(fast.state_dict().items(), ref.state_dict().values()):
            np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-4, atol=1e-6, err_msg=name)
        self.assertFalse(torch.equal(fast.net.last.weight, model.net.last.weight))  # it did adapt
        with torch.no_grad():  # the features it returns are the adapted model's
            for F, o in ((F_a_fast, ops[0]), (F_b_fast, ops[1])):
                np.testing.assert_allclose(F.numpy(), fast.features(o).numpy(), rtol=1e-4, atol=1e-5)

    def test_tta_adam_matches_torch_adam(self):
        from fmatch_cli.matching.tta import Adam

        torch.manual_seed(0)
        w1 = torch.randn(5, 3, requires_grad=True)
        w2 = w1.detach().clone().requires_grad_()
        ours, ref = Adam([w1], lr=0.01), torch.optim.Adam([w2], lr=0.01)
        target = torch.randn(5, 3)
        for _ in range(20):
            for w, opt in ((w1, ours), (w2, ref)):
                opt.zero_grad()
                ((w - target) ** 3).abs().sum().backward()
                opt.step()
        np.testing.assert_allclose(w1.detach().numpy(), w2.detach().numpy(), rtol=1e-6, atol=1e-7)

    def test_batch_resumes_and_reports_a_broken_pair(self):
        d = tempfile.mkdtemp(dir=self.tmp.name)
        broken = os.path.join(d, "broken.off")
        with open(broken, "w") as fh:
            fh.write("OFF\n3 1 0\n0 0 0\n")
        pairs = os.path.join(d, "pairs.txt")
        with open(pairs, "w") as fh:
            fh.write(f"{self.files[0]} {self.files[1]}\n{broken} {self.files[1]}\n{self.files[1]} {self.files[2]}\n")
        out = os.path.join(d, "out")
        r = self.run_match("--pairs", pairs, "--out-dir", out, "--tta", "0")
        self.assertEqual(r.returncode, 5, r.stderr)
        self.assertIn("broken.off", r.stderr)
        self.assertNotIn("Traceback", r.stderr)
        done = sorted(os.listdir(out))
        self.assertEqual(done, ["s0__s1.txt", "s1__s2.txt"])
        stamp = os.path.getmtime(os.path.join(out, "s0__s1.txt"))
        os.remove(os.path.join(out, "s1__s2.txt"))
        r = self.run_match("--pairs", pairs, "--out-dir", out, "--tta", "0", "--shard", "1/1")
        self.assertEqual(r.returncode, 5)
        self.assertEqual(os.path.getmtime(os.path.join(out, "s0__s1.txt")), stamp)  # skipped, not redone
        self.assertTrue(os.path.exists(os.path.join(out, "s1__s2.txt")))
        self.assertFalse([f for f in os.listdir(out) if f.startswith(".tmp")])

    def test_zoomout_places_a_part_in_the_files_frame(self):
        """--method zoomout with a partial A: the half of the bumpy sphere above a plane, in the
        files' frame, is placed on the whole by the rigid registration, and each vertex goes to
        its nearest vertex (here the ground truth); with the registration off, the axiomatic map
        alone is not exact."""
        v, f, _ = bumpy_sphere()
        keep = v[f].mean(1)[:, 2] > 0.0
        used = np.unique(f[keep])
        pos = np.full(len(v), -1)
        pos[used] = np.arange(len(used))
        full, part = os.path.join(self.tmp.name, "bumpy_full.obj"), os.path.join(self.tmp.name, "bumpy_half.obj")
        trimesh.Trimesh(v, f, process=False).export(full)
        trimesh.Trimesh(v[used], pos[f[keep]], process=False).export(part)
        res = Matcher(method="zoomout", cache_dir=self.cache, k=30).match(part, full)
        self.assertTrue(res.info["partial"] and res.info["rigid"]["used"])
        np.testing.assert_array_equal(res.p2p_ab, used)
        self.assertEqual(res.C_ba.shape, (30, 30))
        off = Matcher(method="zoomout", cache_dir=self.cache, k=30,
                      settings=DEFAULTS.replace(**{"partial.rigid": False})).match(part, full)
        self.assertNotIn("rigid", off.info)
        self.assertLess((off.p2p_ab == used).mean(), 1.0)

    def test_zoomout_baseline_needs_no_model(self):
        """An asymmetric bumpy sphere matched to a re-ordered copy of itself: near the true map."""
        import trimesh

        v, faces, rng = bumpy_sphere()
        base = trimesh.Trimesh(v, faces, process=False)
        perm = rng.permutation(len(v))
        a = os.path.join(self.tmp.name, "bumpy.obj")
        b = os.path.join(self.tmp.name, "bumpy_perm.obj")
        trimesh.Trimesh(v, base.faces, process=False).export(a)
        inv = np.argsort(perm)  # vertex i of A is vertex inv[i] of B
        trimesh.Trimesh(v[perm], inv[base.faces], process=False).export(b)
        res = Matcher(method="zoomout", cache_dir=self.cache, k=30).match(a, b)
        mb = load_mesh(b)
        err = geodesic_errors(mb.vertices, mb.faces, res.p2p_ab, np.arange(len(v)), inv).mean()
        rand = geodesic_errors(mb.vertices, mb.faces, rng.integers(0, len(v), len(v)), np.arange(len(v)), inv).mean()
        self.assertLess(err, rand / 10)


@unittest.skipUnless(os.path.exists(os.path.join(SHIPPED_DIR, SHIPPED["faust"])),
                     "the shipped model is not installed (src/fmatch_cli/models/faust.pt)")
class TestShippedModel(unittest.TestCase):
    @pytest.mark.slow  # over 10 s: `pytest -m 'not slow'` skips it
    def test_example_humans_match_with_low_error(self):
        """CC0 human rest -> run pose (same vertex order: the ground truth is the identity): the
        shipped model beats the training-free path (--method zoomout), in mean error and in the
        share of vertices matched exactly, and a random map by a large factor. Measured (x100):
        0.096 with 90% exact, zoomout 0.21 with 78% exact, random 74."""
        with tempfile.TemporaryDirectory() as d:
            maps = {}
            for name, extra in (("network", ("--tta", "0")), ("zoomout", ("--method", "zoomout"))):
                out = os.path.join(d, f"{name}.txt")
                r = fmatch("match", REST, RUN, "-o", out, *extra, "--cache-dir", os.path.join(d, "c"), "-q")
                self.assertEqual(r.returncode, 0, r.stderr)
                maps[name] = np.loadtxt(out, dtype=np.int64)
        mb = load_mesh(RUN)
        ident = np.arange(mb.n_vertices)
        err = {k: geodesic_errors(mb.vertices, mb.faces, p, ident, ident) for k, p in maps.items()}
        rand = geodesic_errors(mb.vertices, mb.faces, np.random.default_rng(0).integers(0, mb.n_vertices,
                                                                                    mb.n_vertices), ident, ident)
        self.assertLess(err["network"].mean(), err["zoomout"].mean())
        self.assertGreater((err["network"] == 0).mean(), (err["zoomout"] == 0).mean())
        self.assertLess(err["network"].mean(), rand.mean() / 100)

    def test_both_shipped_models_load_by_name(self):
        from fmatch_cli.nn.checkpoint import load_model

        for name in ("faust", "smal"):
            if not os.path.exists(os.path.join(SHIPPED_DIR, SHIPPED[name])):
                continue
            model, cfg = load_model(name)
            self.assertEqual(cfg["k"], 200)
            # people: intrinsic input; animals: coordinates in the canonical pose (docs/pose.md)
            self.assertEqual(cfg["model"]["input_type"], "wks" if name == "faust" else "xyz")
            if name == "smal":
                self.assertEqual(cfg["model"]["rotation"], "canonical")
            learned = model.learned()
            self.assertTrue(0 < learned["gamma"] <= 1 and learned["lambda_"] > 0)

    def test_a_part_in_its_full_shapes_pose_is_placed_by_the_rigid_fit(self):
        """The upper half of the CC0 rest human, turned and moved at random, matched to the whole
        rest human (a part in its full shape's pose, in another frame): the rigid registration
        finds the motion (residual ~0 vertex spacings) and the map searched again with the moved
        coordinates is nearly exact, and TTA is skipped; without it the map is the partial model's
        alone. Measured (x100): 0.11 with it, 30.8 without."""
        mesh = load_mesh(REST)
        v, f = mesh.vertices, mesh.faces
        with tempfile.TemporaryDirectory() as d:
            part, used = turned_upper_half(REST, os.path.join(d, "upper.obj"))
            errs = {}
            for rigid in (None, 0):  # the defaults (adaptive TTA), then without the registration or TTA
                opts = {} if rigid is None else dict(settings=DEFAULTS.replace(**{"partial.rigid": False}), tta=0)
                res = Matcher(cache_dir=os.path.join(d, "c"), **opts).match(part, REST)
                self.assertTrue(res.info["partial"])
                errs[rigid] = geodesic_errors(v, f, res.p2p_ab, np.arange(len(used)), used).mean() * 100
                if rigid is None:
                    self.assertTrue(res.info["rigid"]["used"])
                    self.assertLess(res.info["rigid"]["residual"], 0.05)
                    # a part the registration placed keeps the trained weights' map: no TTA step
                    self.assertEqual((res.info["tta_steps"], res.info["tta_stop"]), (0, "rigid"))
                else:
                    self.assertNotIn("rigid", res.info)
        self.assertLess(errs[None], 0.5)
        self.assertLess(errs[None], errs[0])

    def test_a_part_adapts_only_with_partial_adapt(self):
        """--tta auto on a part that nothing places (registration off): by default its trained
        weights' map is written (tta_stop partial, no step); with tta.partial_adapt it adapts."""
        with tempfile.TemporaryDirectory() as d:
            part, _ = turned_upper_half(REST, os.path.join(d, "upper.obj"))
            steps = {}
            for adapt in (False, True):
                settings = DEFAULTS.replace(**{"partial.rigid": False, "tta.partial_adapt": adapt,
                                               "tta.max_steps": 3, "tta.far_max_steps": 3})
                info = Matcher(cache_dir=os.path.join(d, "c"), settings=settings).match(part, REST).info
                self.assertTrue(info["partial"])
                steps[adapt] = (info["tta_steps"], info["tta_stop"])
        self.assertEqual(steps[False], (0, "partial"))
        self.assertGreater(steps[True][0], 0)

    @pytest.mark.slow  # over 10 s: `pytest -m 'not slow'` skips it
    def test_a_part_in_another_pose_is_matched_by_its_anchored_piece(self):
        """A bumpy plate folded along a line, cut short, turned and moved, matched to the flat
        plate (a part in another pose: no one rigid motion places it, residual ~2 vertex
        spacings): the anchored map of its larger placed side replaces the network's map and
        TTA is skipped; without it the map is the network's. Measured: 0.004 against 0.19; the
        part as a point cloud, 0.10."""
        v_b, f = bumpy_plate()
        keep_f = v_b[f].mean(1)[:, 0] < 3.5  # cut short
        used = np.unique(f[keep_f])
        pos = np.full(len(v_b), -1)
        pos[used] = np.arange(len(used))
        q = random_rotation(np.random.default_rng(5))
        with tempfile.TemporaryDirectory() as d:
            a, b = os.path.join(d, "folded.obj"), os.path.join(d, "plate.obj")
            v_a = bent(v_b, 2.0, 60.0, plane=(0, 2))[used] @ q.T + [1.0, 0.5, -2.0]  # folded, turned, moved
            trimesh.Trimesh(v_a, pos[f[keep_f]], process=False).export(a)
            trimesh.Trimesh(v_b, f, process=False).export(b)
            errs = {}
            for anchored in (True, False):
                res = Matcher(cache_dir=os.path.join(d, "c"), settings=DEFAULTS.replace(**{"partial.anchored": anchored}),
                              tta="auto" if anchored else 0).match(a, b)
                self.assertTrue(res.info["partial"])
                self.assertFalse(res.info["rigid"]["used"])
                errs[anchored] = np.linalg.norm(v_b[res.p2p_ab] - v_b[used], axis=1).mean()
                if anchored:
                    self.assertTrue(res.info["anchored"]["used"])
                    # kept where the part's confidence of it is at least the network map's
                    about = res.info["anchored"]
                    self.assertGreaterEqual(about["confidence"], about["confidence_before"])
                    self.assertEqual((res.info["tta_steps"], res.info["tta_stop"]), (0, "anchored"))
                    # scored with the matcher's confidence settings, not the defaults
                    p = DEFAULTS.confidence.partial
                    lower = DEFAULTS.replace(**{"confidence.partial": dict(p, intercept=p["intercept"] - 3.0)})
                    again = Matcher(cache_dir=os.path.join(d, "c"), settings=lower, tta=0).match(a, b).info
                    self.assertLess(again["anchored"]["confidence"], about["confidence"])
                else:
                    self.assertNotIn("anchored", res.info)
            # the part as a point cloud: a k-nearest graph for the distances, no orientation check
            from conftest import write_mesh

            cloud = write_mesh(os.path.join(d, "folded_points.ply"), v_a)
            res = Matcher(cache_dir=os.path.join(d, "c"), tta=0).match(cloud, b, partial=True)
            self.assertTrue(res.info["anchored"]["used"])
            self.assertIsNone(res.info["anchored"]["orientation"])
            self.assertLess(np.linalg.norm(v_b[res.p2p_ab] - v_b[used], axis=1).mean(), 0.15)
        self.assertLess(errs[True], 0.03)  # the plate's vertex spacing is about 0.07
        self.assertLess(errs[True], 0.25 * errs[False])

    def test_refinement_and_the_large_mesh_path(self):
        """The refinement (ZoomOut with the features joined to the spectral embedding) improves a
        good feature map, refining both directions together improves on one way, ending with the
        transport plan improves on ending with nearest neighbours, plain ZoomOut
        keeps it about as good (these two meshes share their connectivity, which favours the plain
        map); the subset search for large shapes (forced by max_targets < n) stays close to the
        full search."""
        from fmatch_cli.nn.checkpoint import load_model
        from fmatch_cli.fmaps.maps import feature_p2p
        from fmatch_cli.matching.network_map import network_p2p
        from fmatch_cli.nn.diffusion_net import ShapeOps
        from fmatch_cli.spectral.preprocess import load_shape

        model, _ = load_model(None)
        _, sa, _ = load_shape(REST)
        _, sb, _ = load_shape(RUN)
        oa, ob = ShapeOps.from_shape(sa), ShapeOps.from_shape(sb)
        ident = np.arange(ob.n)
        err = lambda p: geodesic_errors(sb.vertices, sb.faces, p.numpy(), ident, ident).mean() * 100
        with torch.no_grad():
            F_a, F_b = model.features(oa), model.features(ob)
            faces = dict(faces_a=sa.faces)
            plain, C_plain, none = network_p2p(F_a, F_b, oa, ob, sb.faces, refine=0, **faces)
            one_way, _, none2 = network_p2p(F_a, F_b, oa, ob, sb.faces, bijective=False, **faces)
            refined, C, refined_ba = network_p2p(F_a, F_b, oa, ob, sb.faces, **faces)
            nearest, _, nearest_ba = network_p2p(F_a, F_b, oa, ob, sb.faces, sinkhorn=False, **faces)
            zoomout = network_p2p(F_a, F_b, oa, ob, sb.faces, feature_weight=0, **faces)[0]
            subset, _, subset_ba = network_p2p(F_a, F_b, oa, ob, sb.faces, max_targets=1500, **faces)
        self.assertIsNone(none)
        self.assertIsNone(none2)
        self.assertTrue(torch.equal(plain, feature_p2p(F_a, F_b)))
        self.assertEqual(tuple(C.shape), (oa.evecs.shape[1],) * 2)
        self.assertEqual(tuple(C_plain.shape), tuple(C.shape))
        self.assertEqual(tuple(refined_ba.shape), (ob.n,))
        # measured: plain 0.79, plain ZoomOut 0.71, one way 0.34, both ways 0.12 (B -> A 0.12),
        # both ways ending with nearest neighbours 0.23 (0.15), both ways over a subset of 1500 of
        # 3012 vertices (no transport plan there) 0.35 (0.24)
        self.assertLess(err(one_way), 0.7 * err(plain))
        self.assertLess(err(refined), 0.9 * err(one_way))
        self.assertLess(err(refined), 0.8 * err(nearest))
        self.assertLess(err(refined_ba), err(nearest_ba))
        self.assertLess(err(refined_ba), 0.7 * err(plain))
        self.assertLess(err(zoomout), err(plain) + 0.5)
        self.assertLess(err(subset), err(refined) + 0.5)
        self.assertLess(err(subset_ba), err(refined_ba) + 0.5)


def bumpy_sphere():
    """(vertices, faces, rng): an icosphere with three bumps, without symmetries."""
    base = trimesh.creation.icosphere(subdivisions=3)
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(3, 3))
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    v = base.vertices * (1 + sum(h * np.exp(-((base.vertices - c) ** 2).sum(1) / 0.15)
                                 for h, c in zip((0.5, 0.3, 0.2), centres)))[:, None]
    return v, base.faces, rng


def bumpy_plate(nx=57, ny=19, length=4.0, width=1.3):
    """(vertices, faces): a 4 x 1.3 grid in the plane z = 0 with two bumps (no symmetry)."""
    x, y = np.meshgrid(np.linspace(0, length, nx), np.linspace(0, width, ny), indexing="ij")
    z = (0.3 * np.exp(-((x - 0.8) ** 2 + (y - 0.4) ** 2) / 0.06)
         + 0.25 * np.exp(-((x - 3.1) ** 2 + (y - 0.9) ** 2) / 0.06))
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    a = i * ny + j
    b, c = a + 1, a + ny
    faces = np.concatenate([np.stack([a, c, c + 1], -1).reshape(-1, 3), np.stack([a, c + 1, b], -1).reshape(-1, 3)])
    return np.stack([x, y, z], -1).reshape(-1, 3), faces


def turned_upper_half(path, out):
    """(out, used): the faces of the mesh at `path` above the median height along its longest
    axis, turned and moved at random, written to `out`; used (n_part,) are the mesh's vertices
    the part keeps, in the part's vertex order (its ground truth on the whole mesh)."""
    mesh = load_mesh(path)
    v, f = mesh.vertices, mesh.faces
    up = int(np.argmax(np.ptp(v, axis=0)))
    keep = v[f].mean(1)[:, up] > np.median(v[:, up])
    used = np.unique(f[keep])
    pos = np.full(len(v), -1)
    pos[used] = np.arange(len(used))
    q = random_rotation(np.random.default_rng(3))
    trimesh.Trimesh(v[used] @ q.T + np.array([0.3, -0.2, 1.0]), pos[f[keep]], process=False).export(out)
    return out, used


class TestBatchInternalError(unittest.TestCase):
    def test_an_unexpected_exception_fails_only_its_pair(self):
        from fmatch_cli.matching import batch as M

        class Boom:
            def match(self, a, b, both=False, partial=None):
                raise RuntimeError("solver exploded")

        M._worker["m"] = Boom()
        with tempfile.TemporaryDirectory() as d:
            idx, err, _, _ = M._run_pair((7, "a.off", "b.off", os.path.join(d, "o.txt"), None))
            self.assertEqual(idx, 7)
            self.assertIn("RuntimeError: solver exploded", err)
            self.assertFalse(os.listdir(d))
