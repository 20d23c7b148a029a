"""Training: the loss goes down, resume is exact, checkpoints are validated."""
import os
import signal
import subprocess
import sys
import tempfile
import unittest

import numpy as np
import torch

torch.set_num_threads(1)  # more threads than free cores spin-wait
import trimesh

from fmatch_cli.nn.checkpoint import load_model, read_checkpoint
from fmatch_cli.errors import CheckpointError
from fmatch_cli.train.trainer import Trainer, TrainConfig, pair_step_loss

HERE = os.path.dirname(os.path.abspath(__file__))
EXAMPLES = os.path.join(HERE, "..", "examples", "meshes")
SMALL = dict(width=16, c_out=32, k_eig=16)


def small_cfg(steps, **kw):
    return TrainConfig(steps=steps, k=30, sample=300, model=SMALL, checkpoint_every=1e9, **kw)


def write_spheres(folder):
    """Three smooth deformations of an icosphere with the same connectivity."""
    base = trimesh.creation.icosphere(subdivisions=3)
    files = []
    for i, s in enumerate([(1, 1, 1), (1.3, 0.9, 1), (0.8, 1.1, 1.2)]):
        v = base.vertices * np.array(s)
        v = v + 0.1 * np.sin(3 * base.vertices[:, [1, 2, 0]]) * i
        p = os.path.join(folder, f"s{i}.obj")
        trimesh.Trimesh(v, base.faces, process=False).export(p)
        files.append(p)
    return files


class TestTraining(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        cls.files = write_spheres(cls.tmp.name)
        cls.cache = os.path.join(cls.tmp.name, "cache")

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def _fixed_loss(self, trainer):
        with torch.no_grad():
            g = torch.Generator().manual_seed(123)
            return float(pair_step_loss(trainer.model, trainer.ops[0], trainer.ops[1], 300, g)[0])

    def test_training_lowers_the_loss_on_the_example_humans(self):
        files = [os.path.join(EXAMPLES, f) for f in ("human_rest_3k.obj", "human_run01_3k.obj",
                                                     "human_fight01_3k.obj")]
        out = os.path.join(self.tmp.name, "human.pt")
        tr = Trainer(files, small_cfg(20), out, cache_dir=self.cache, log=lambda *a: None)
        before = self._fixed_loss(tr)
        tr.run()
        after = self._fixed_loss(tr)
        self.assertLess(after, 0.9 * before)
        model, cfg = load_model(out)
        self.assertEqual(cfg["train"]["steps"], 20)
        self.assertIn("lambda_", cfg["learned"])
        self.assertNotEqual(cfg["learned"]["lambda_"], 100.0)  # lambda is learned

    def _run_seeing_losses(self, tr):
        """Run the trainer; [(ops_x, ops_y, partial_y)] of every step's loss."""
        seen, loss = [], tr._loss

        def spy(ops_x, ops_y, augment, partial_y=None):
            seen.append((ops_x, ops_y, partial_y))
            return loss(ops_x, ops_y, augment, partial_y)

        tr._loss = spy
        tr.run()
        return seen

    def _whole_and_resumed(self, cfg, a, b):
        """(checkpoint a, checkpoint b): cfg() trained to its end into a, and into b interrupted by
        a real SIGINT after step 3 and resumed from there to its end."""
        Trainer(self.files, cfg(), a, cache_dir=self.cache, log=lambda *x: None).run()

        def interrupt(step, stats):
            if step == 3:
                os.kill(os.getpid(), signal.SIGINT)

        with self.assertRaises(KeyboardInterrupt):
            Trainer(self.files, cfg(), b, cache_dir=self.cache, on_step=interrupt, log=lambda *x: None).run()
        resumed = Trainer(self.files, cfg(), b, cache_dir=self.cache, resume=True, log=lambda *x: None)
        self.assertEqual(resumed.step, 3)
        resumed.run()
        return read_checkpoint(a), read_checkpoint(b)

    def test_resume_reproduces_the_uninterrupted_run(self):
        a = os.path.join(self.tmp.name, "a.pt")
        b = os.path.join(self.tmp.name, "b.pt")
        Trainer(self.files, small_cfg(6), a, cache_dir=self.cache, log=lambda *x: None).run()
        def interrupt(step, stats):  # a real SIGINT after step 3, as from Ctrl-C
            if step == 3:
                os.kill(os.getpid(), signal.SIGINT)

        with self.assertRaises(KeyboardInterrupt):
            Trainer(self.files, small_cfg(6), b, cache_dir=self.cache, on_step=interrupt, log=lambda *x: None).run()
        self.assertEqual(read_checkpoint(b)["train_state"]["step"], 3)
        Trainer(self.files, small_cfg(6), b, cache_dir=self.cache, resume=True, log=lambda *x: None).run()
        sa, sb = read_checkpoint(a)["model"], read_checkpoint(b)["model"]
        for name in sa:
            self.assertTrue(torch.equal(sa[name], sb[name]), name)

    def test_init_starts_from_the_weights_with_a_fresh_schedule(self):
        src = os.path.join(self.tmp.name, "init_src.pt")
        Trainer(self.files, small_cfg(3), src, cache_dir=self.cache, log=lambda *x: None).run()
        out = os.path.join(self.tmp.name, "init_out.pt")
        tr = Trainer(self.files, small_cfg(3, seed=7), out, cache_dir=self.cache, init=src, log=lambda *x: None)
        self.assertEqual(tr.step, 0)
        self.assertEqual(tr.sched.get_last_lr()[0], tr.cfg.lr)
        for name, w in read_checkpoint(src)["model"].items():
            self.assertTrue(torch.equal(tr.model.state_dict()[name], w), name)
        wide = TrainConfig(steps=3, k=30, sample=300, model=dict(SMALL, width=24), checkpoint_every=1e9)
        with self.assertRaisesRegex(CheckpointError, "another architecture"):
            Trainer(self.files, wide, out, cache_dir=self.cache, init=src, log=lambda *x: None)

    def test_validation_keeps_the_best_checkpoint(self):
        errors = iter([5.0, 3.0, 4.0])
        out = os.path.join(self.tmp.name, "val.pt")
        tr = Trainer(self.files, small_cfg(3), out, cache_dir=self.cache, log=lambda *x: None,
                     validator=lambda model: next(errors), val_every=1)
        tr.run()
        self.assertEqual(tr.best_path, os.path.join(self.tmp.name, "val.best.pt"))
        best = read_checkpoint(tr.best_path)
        self.assertEqual(best["train_state"]["step"], 2)
        self.assertEqual(best["config"]["train"]["validation"], [[1, 5.0], [2, 3.0]])
        self.assertEqual(read_checkpoint(out)["train_state"]["step"], 3)
        # a resumed run remembers the earlier validations: a worse one does not replace the best
        more = iter([3.5])
        cfg = small_cfg(4)
        Trainer(self.files, cfg, out, cache_dir=self.cache, resume=True, log=lambda *x: None,
                validator=lambda model: next(more), val_every=1).run()
        self.assertEqual(read_checkpoint(tr.best_path)["train_state"]["step"], 2)
        self.assertEqual(read_checkpoint(out)["config"]["train"]["validation"][-1], [4, 3.5])

    def test_partial_steps_pair_a_full_x_with_a_part_of_y(self):
        """--partial 1: every step's Y is a pool part of shape j, with its partial_diag target;
        X stays the full shape i. --partial 0 never draws from the partial stream."""
        from fmatch_cli.nn.losses import partial_diag

        out = os.path.join(self.tmp.name, "partial.pt")
        logged, progress = [], []
        tr = Trainer(self.files, small_cfg(4, partial=1.0, partial_variants=2), out, cache_dir=self.cache,
                     log=logged.append, on_pool=lambda done, total: progress.append((done, total)))
        self.assertEqual([len(p) for p in tr.pool], [2, 2, 2])
        self.assertEqual([p.kind for p in tr.pool[0]], ["cut", "holes"])
        self.assertEqual(progress[-1], (6, 6))
        self.assertIn("partial shapes: 6 in the pool (3 plane cuts, 3 with holes,", logged[0])
        seen = self._run_seeing_losses(tr)
        self.assertEqual(len(seen), 4)
        parts = {id(p.ops): p for ps in tr.pool for p in ps}
        for ops_x, ops_y, diag in seen:
            self.assertTrue(any(ops_x is o for o in tr.ops))                  # X: a full training shape
            part = parts[id(ops_y)]                                          # Y: a part, with its target
            self.assertLess(part.area_ratio, 0.95)
            self.assertTrue(torch.equal(diag, partial_diag(30, part.area_ratio)))
        train = read_checkpoint(out)["config"]["train"]
        self.assertEqual((train["partial"], train["partial_variants"]), (1.0, 2))
        full = Trainer(self.files, small_cfg(2), os.path.join(self.tmp.name, "full.pt"), cache_dir=self.cache,
                       log=lambda *x: None)
        before = full.partial_rng.bit_generator.state
        full.run()
        self.assertEqual(full.pool, [])
        self.assertEqual(full.partial_rng.bit_generator.state, before)
        self.assertNotIn("partial_rng", read_checkpoint(full.out)["train_state"])

    def test_resume_with_partial_shapes_reproduces_the_uninterrupted_run(self):
        cfg = lambda: small_cfg(6, partial=0.5, partial_variants=2)
        sa, sb = self._whole_and_resumed(cfg, *(os.path.join(self.tmp.name, n) for n in ("pa.pt", "pb.pt")))
        self.assertEqual(sa["train_state"]["partial_rng"], sb["train_state"]["partial_rng"])
        for name in sa["model"]:
            self.assertTrue(torch.equal(sa["model"][name], sb["model"][name]), name)
        # a checkpoint written without partial shapes has no partial stream to resume
        plain = os.path.join(self.tmp.name, "plain.pt")
        Trainer(self.files, small_cfg(1), plain, cache_dir=self.cache, log=lambda *x: None).run()
        with self.assertRaisesRegex(CheckpointError, "partial_rng"):
            Trainer(self.files, cfg(), plain, cache_dir=self.cache, resume=True, log=lambda *x: None)

    def test_remesh_steps_pair_a_shape_with_a_remeshed_copy_of_y(self):
        """--remesh 1: every step's Y is a pool copy of shape j (a whole shape, no partial
        target); X stays the shape i. The pool is the same for the same seed."""
        out = os.path.join(self.tmp.name, "remesh.pt")
        logged, progress = [], []
        tr = Trainer(self.files, small_cfg(4, remesh=1.0, remesh_variants=2), out, cache_dir=self.cache,
                     log=logged.append, on_pool=lambda done, total: progress.append((done, total)))
        self.assertEqual([len(r) for r in tr.remade], [2, 2, 2])
        self.assertEqual(tr.pool, [])
        self.assertEqual(progress[-1], (6, 6))
        self.assertIn("remeshed shapes: 6 in the pool (", logged[0])
        counts = [r.n_vertices for rs in tr.remade for r in rs]
        self.assertTrue(all(0.55 * 642 < n < 4.4 * 642 for n in counts) and len(set(counts)) > 1, counts)
        seen = self._run_seeing_losses(tr)
        self.assertEqual(len(seen), 4)
        copies = {id(r.ops): r for rs in tr.remade for r in rs}
        for ops_x, ops_y, diag in seen:
            self.assertTrue(any(ops_x is o for o in tr.ops))
            self.assertIn(id(ops_y), copies)
            self.assertIsNone(diag)
        ckpt = read_checkpoint(out)
        self.assertEqual((ckpt["config"]["train"]["remesh"], ckpt["config"]["train"]["remesh_variants"]), (1.0, 2))
        self.assertIn("remesh_rng", ckpt["train_state"])
        self.assertNotIn("partial_rng", ckpt["train_state"])
        xyz = lambda t: [r.ops.xyz for rs in t.remade for r in rs]
        again = Trainer(self.files, small_cfg(4, remesh=1.0, remesh_variants=2), out, cache_dir=self.cache,
                        log=lambda *x: None)
        self.assertTrue(all(torch.equal(a, b) for a, b in zip(xyz(tr), xyz(again))))
        other = Trainer(self.files, small_cfg(4, remesh=1.0, remesh_variants=2, seed=1), out, cache_dir=self.cache,
                        log=lambda *x: None)
        self.assertFalse(all(a.shape == b.shape and torch.equal(a, b) for a, b in zip(xyz(tr), xyz(other))))
        plain = Trainer(self.files, small_cfg(1), out, cache_dir=self.cache, log=lambda *x: None)
        before = plain.remesh_rng.bit_generator.state
        plain.run()
        self.assertEqual((plain.remade, plain.remesh_rng.bit_generator.state), ([], before))

    def test_resume_with_remeshed_and_partial_shapes_reproduces_the_uninterrupted_run(self):
        """Partial first, else remeshed: both kinds of Y occur, and a resume continues exactly."""
        cfg = lambda **kw: small_cfg(6, **{**dict(partial=0.3, partial_variants=2, remesh=0.6, remesh_variants=2),
                                           **kw})
        a = os.path.join(self.tmp.name, "ra.pt")
        b = os.path.join(self.tmp.name, "rb.pt")
        first = Trainer(self.files, cfg(), a, cache_dir=self.cache, log=lambda *x: None)
        draws = [first._draw() for _ in range(6)]
        self.assertEqual({None if y is None else y[0] for _, _, y in draws}, {None, "partial", "remesh"})
        sa, sb = self._whole_and_resumed(cfg, a, b)
        self.assertEqual(sa["train_state"]["remesh_rng"], sb["train_state"]["remesh_rng"])
        for name in sa["model"]:
            self.assertTrue(torch.equal(sa["model"][name], sb["model"][name]), name)
        with self.assertWarnsRegex(UserWarning, "--remesh 0.6 --remesh-variants 2; it continues with "
                                                "--remesh 0.6 --remesh-variants 3"):
            Trainer(self.files, cfg(remesh_variants=3), b, cache_dir=self.cache, resume=True, log=lambda *x: None)
        plain = os.path.join(self.tmp.name, "rplain.pt")
        Trainer(self.files, small_cfg(1), plain, cache_dir=self.cache, log=lambda *x: None).run()
        with self.assertRaisesRegex(CheckpointError, "remesh_rng"):
            Trainer(self.files, small_cfg(6, remesh=0.5), plain, cache_dir=self.cache, resume=True,
                    log=lambda *x: None)

    def test_processes_share_the_remeshed_pools_spectra(self):
        """remesh_pool's shards (rank, world) together fill the cache with every copy, each once."""
        from unittest import mock

        from fmatch_cli.io.mesh import load_mesh
        from fmatch_cli.spectral import cache as cache_mod
        from fmatch_cli.train.trainer import remesh_pool

        meshes, names = [load_mesh(f) for f in self.files], ["s0", "s1", "s2"]
        computed, compute = [], cache_mod.compute_spectral
        cache = os.path.join(self.tmp.name, "shard_cache")
        with mock.patch.object(cache_mod, "compute_spectral", lambda m, k: computed.append(1) or compute(m, k)):
            self.assertEqual(remesh_pool(meshes, names, 20, 2, 0, cache, shard=(0, 2)), [])
            self.assertEqual(len(computed), 3)  # copies 0, 2, 4 of the 6
            remesh_pool(meshes, names, 20, 2, 0, cache, shard=(1, 2))
            pool = remesh_pool(meshes, names, 20, 2, 0, cache)
        self.assertEqual((len(computed), [len(p) for p in pool]), (6, [2, 2, 2]))

    def test_bad_checkpoints_give_a_clear_error(self):
        junk = os.path.join(self.tmp.name, "junk.pt")
        with open(junk, "wb") as fh:
            fh.write(b"not a checkpoint at all")
        foreign = os.path.join(self.tmp.name, "foreign.pt")
        torch.save({"weights": torch.zeros(3)}, foreign)
        for path in (junk, foreign, os.path.join(self.tmp.name, "missing.pt")):
            with self.assertRaises(CheckpointError):
                load_model(path)
        other = os.path.join(self.tmp.name, "other.pt")
        torch.save({"fmatch_checkpoint": 99, "config_json": "{}", "model": {}}, other)
        with self.assertRaisesRegex(CheckpointError, "format 99"):
            load_model(other)
        r = subprocess.run([sys.executable, "-m", "fmatch_cli.cli", "match", self.files[0], self.files[1],
                            "-o", os.path.join(self.tmp.name, "x.txt"), "--model", junk, "--no-cache"],
                           capture_output=True, text=True)
        self.assertEqual(r.returncode, 4, r.stderr)
        self.assertNotIn("Traceback", r.stderr)
        self.assertEqual(len(r.stderr.strip().splitlines()), 1)
        self.assertFalse(os.path.exists(os.path.join(self.tmp.name, "x.txt")))


if __name__ == "__main__":
    unittest.main()
