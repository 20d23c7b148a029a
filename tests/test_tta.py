"""The adaptive TTA rule: its stopping test on synthetic loss sequences, and the rule on small
meshes (a shape with itself has nothing to adapt to; two different shapes keep falling)."""
import copy
import dataclasses
import json
import math
import os
import subprocess
import sys
import tempfile
import unittest
from unittest import mock

import numpy as np
import pytest
import torch
from click.testing import CliRunner

torch.set_num_threads(1)

from fmatch_cli.nn.checkpoint import load_model  # noqa: E402
from fmatch_cli.cli import cli  # noqa: E402
from fmatch_cli.errors import FmatchError  # noqa: E402
from fmatch_cli.matching import Matcher  # noqa: E402
from fmatch_cli.matching.partial import map_distortions  # noqa: E402
from fmatch_cli.matching.tta import adaptive_tta, loss_plateau  # noqa: E402
from fmatch_cli.settings import DEFAULTS  # noqa: E402


def TTAPolicy(**fields):
    """The adaptive rule's settings with these fields replaced (200 vertices a step: faster)."""
    return dataclasses.replace(DEFAULTS.tta, sample=200, **fields)


def with_policy(policy):
    return dataclasses.replace(DEFAULTS, tta=policy)
from fmatch_cli.nn.diffusion_net import ShapeOps  # noqa: E402
from fmatch_cli.spectral.preprocess import load_shape  # noqa: E402
from fmatch_cli.train.trainer import Trainer  # noqa: E402

from test_train import small_cfg, write_spheres  # noqa: E402


def first_stop(losses, window, min_drop):
    """Number of losses seen when loss_plateau first says stop (None: never)."""
    for n in range(1, len(losses) + 1):
        if loss_plateau(losses[:n], window, min_drop):
            return n
    return None


class TestLossPlateau(unittest.TestCase):
    def setUp(self):
        self.noise = np.random.default_rng(0).normal(size=200)

    def test_flat_noisy_loss_stops_as_soon_as_two_windows_are_seen(self):
        flat = list(100 + 0.3 * self.noise)
        self.assertEqual(first_stop(flat, 5, 0.02), 10)

    def test_steadily_falling_loss_never_stops(self):
        falling = [100 * 0.99 ** t + 0.1 * e for t, e in zip(range(200), self.noise)]  # 1% per step
        self.assertIsNone(first_stop(falling, 5, 0.02))

    def test_falls_then_flattens_stops_after_the_fall(self):
        curve = [100 * (0.5 + 0.5 * math.exp(-t / 8)) + 0.1 * e for t, e in zip(range(200), self.noise)]
        n = first_stop(curve, 5, 0.02)
        self.assertIsNotNone(n)
        self.assertGreater(n, 20)  # not while it still falls quickly (about 6% per window at t = 20)
        self.assertLess(n, 60)     # but once the fall is below 2% per window (t ~ 45)

    def test_needs_two_windows_and_a_positive_window(self):
        self.assertFalse(loss_plateau([1.0] * 9, 5, 0.02))
        self.assertFalse(loss_plateau([1.0] * 50, 0, 0.02))


class TestAdaptiveTTA(unittest.TestCase):
    """The rule on a tiny model trained on spheres."""

    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        cls.files = write_spheres(cls.tmp.name)
        cls.cache = os.path.join(cls.tmp.name, "cache")
        cls.model_path = os.path.join(cls.tmp.name, "tiny.pt")
        Trainer(cls.files, small_cfg(5), cls.model_path, cache_dir=cls.cache, log=lambda *a: None).run()
        cls.model, cfg = load_model(cls.model_path)
        cls.shapes = [load_shape(f, int(cfg["k"]), cls.cache)[1] for f in cls.files]
        cls.ops = [ShapeOps.from_shape(s) for s in cls.shapes]

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def adapt(self, i, j, policy):
        return adaptive_tta(self.model, self.ops[i], self.ops[j], policy)

    def test_stops_early_on_a_shape_with_itself_and_goes_on_between_two_shapes(self):
        policy = TTAPolicy(window=5, min_drop=0.01, max_steps=25, far_loss=math.inf)
        _, _, same = self.adapt(0, 0, policy)
        _, _, other = self.adapt(1, 2, policy)
        self.assertEqual(same["tta_stop"], "plateau")
        self.assertEqual(same["tta_steps"], 10)  # the first plateau test it can make
        self.assertEqual(other["tta_stop"], "budget")
        self.assertEqual(other["tta_steps"], 25)
        self.assertLess(other["tta_loss_last"], other["tta_loss_first"])
        self.assertEqual(same["tta_scope"], "last")

    def test_a_high_first_loss_adapts_the_last_block_too(self):
        near = TTAPolicy(window=5, min_drop=0.01, max_steps=12, far_loss=math.inf, far_max_steps=15)
        _, _, info = self.adapt(1, 2, near)
        far = TTAPolicy(window=5, min_drop=0.01, max_steps=12, far_loss=info["tta_loss_first"] - 1,
                        far_max_steps=15)
        tuned, _, far_info = self.adapt(1, 2, far)
        self.assertEqual((info["tta_scope"], info["tta_steps"]), ("last", 12))
        self.assertEqual((far_info["tta_scope"], far_info["tta_steps"]), ("head", 15))
        block = dict(self.model.net.blocks[-1].named_parameters())
        changed = [n for n, p in tuned.net.blocks[-1].named_parameters() if not torch.equal(p, block[n])]
        self.assertTrue(changed)  # the last block did adapt
        ref = copy.deepcopy(self.model)
        with torch.no_grad():
            ref.features(self.ops[1])  # a forward pass clamps the diffusion times in place
        first = dict(ref.net.blocks[0].named_parameters())
        for n, p in tuned.net.blocks[0].named_parameters():  # the first blocks did not adapt
            self.assertTrue(torch.equal(p, first[n]), n)

    def test_near_scope_adapts_every_weight_below_the_far_loss(self):
        policy = TTAPolicy(window=5, min_drop=0.01, max_steps=6, far_loss=math.inf, near_scope="all")
        tuned, _, info = self.adapt(1, 2, policy)
        self.assertEqual((info["tta_scope"], info["tta_steps"]), ("all", 6))
        ref = copy.deepcopy(self.model)
        with torch.no_grad():
            ref.features(self.ops[1])  # a forward pass clamps the diffusion times in place
        first = dict(ref.net.blocks[0].named_parameters())
        changed = [n for n, p in tuned.net.blocks[0].named_parameters() if not torch.equal(p, first[n])]
        self.assertTrue(changed)  # the first block adapted too

    def test_matcher_records_the_rule_and_the_trained_weights_stay(self):
        m = Matcher(self.model_path, cache_dir=self.cache,
                    settings=with_policy(TTAPolicy(window=3, min_drop=0.01, max_steps=8, far_loss=math.inf,
                                                   confident=None)))
        before = {k: v.clone() for k, v in m.model.state_dict().items()}
        info = m.match(self.files[0], self.files[0]).info
        self.assertEqual((info["tta"], info["tta_scope"], info["tta_stop"], info["tta_steps"]),
                         ("auto", "last", "plateau", 6))
        fixed = Matcher(self.model_path, tta=3, cache_dir=self.cache).match(self.files[0], self.files[1]).info
        self.assertEqual((fixed["tta"], fixed["tta_steps"], fixed["tta_stop"]), ("fixed", 3, "fixed"))
        for k, v in m.model.state_dict().items():
            self.assertTrue(torch.equal(before[k], v), k)
        with self.assertRaises(FmatchError):
            Matcher(self.model_path, tta="often")

    def test_a_doubtful_map_adapts_its_scope_and_a_confident_one_nothing(self):
        def info(confident, models=("tiny",)):  # select=False: the adapted map is written whatever its distortion
            policy = TTAPolicy(window=3, min_drop=0.01, max_steps=8, far_loss=math.inf, doubtful_steps=7,
                               doubtful_scope="head", doubtful_models=list(models), confident=confident,
                               select=False)
            return Matcher(self.model_path, cache_dir=self.cache, settings=with_policy(policy)).match(
                self.files[1], self.files[2]).info
        kept, doubted = info(0.0), info(1.01)  # every map is at least 0 and below 1.01 confident
        self.assertIn("tta_distortion_first", doubted)
        self.assertEqual((kept["tta_steps"], kept["tta_stop"]), (0, "confident"))
        # doubtful_scope, whatever the first loss, for exactly doubtful_steps steps
        self.assertEqual((doubted["tta_scope"], doubted["tta_steps"], doubted["tta_stop"]), ("head", 7, "budget"))
        self.assertEqual(kept["tta_confidence_first"], doubted["tta_confidence_first"])
        self.assertEqual(doubted["tta_kept"], "adapted")
        # an adapted map reports the lower of the two maps' confidences
        self.assertEqual(doubted["confidence"], min(doubted["tta_confidence_first"], doubted["tta_confidence_adapted"]))
        # a model outside doubtful_models writes its doubtful map as it is
        other = info(1.01, models=("faust",))
        self.assertEqual((other["tta_steps"], other["tta_stop"]), (0, "doubtful"))
        self.assertEqual(other["confidence"], other["tta_confidence_first"])

    def test_map_distortions_of_the_identity_and_of_a_shuffle(self):
        shape = self.shapes[1]
        n = shape.vertices.shape[0]
        exact, shuffled = map_distortions(shape, shape, [np.arange(n), np.random.default_rng(0).permutation(n)])
        self.assertLess(exact, 1e-9)
        self.assertGreater(shuffled, 0.3)

    def test_a_doubtful_pair_keeps_the_map_of_lower_distortion(self):
        def info(distortions, select=True):
            policy = TTAPolicy(window=3, min_drop=0.01, max_steps=8, far_loss=math.inf, doubtful_steps=5,
                               doubtful_models=["tiny"], confident=1.01, select=select)
            with mock.patch("fmatch_cli.matching.pipeline.map_distortions", return_value=distortions):
                return Matcher(self.model_path, cache_dir=self.cache, settings=with_policy(policy)).match(
                    self.files[1], self.files[2]).info
        trained, adapted, unselected = info([0.1, 0.2]), info([0.2, 0.1]), info([0.1, 0.2], select=False)
        self.assertEqual(trained["tta_kept"], "trained")
        self.assertEqual(trained["confidence"], trained["tta_confidence_first"])  # the first map was written
        self.assertEqual((adapted["tta_kept"], unselected["tta_kept"]), ("adapted", "adapted"))
        self.assertEqual(adapted["confidence"], unselected["confidence"])  # the adapted map, as without select
        self.assertEqual(adapted["confidence"], min(adapted["tta_confidence_first"], adapted["tta_confidence_adapted"]))
        self.assertEqual((trained["tta_distortion_first"], trained["tta_distortion"]), (0.1, 0.2))
        self.assertEqual(trained["tta_steps"], 5)  # the steps were taken either way

    def test_cli_summary_says_the_trained_weights_map_was_kept(self):
        out = os.path.join(self.tmp.name, "kept.txt")
        args = ["match", self.files[0], self.files[0], "-o", out, "--model", self.model_path,
                "--cache-dir", self.cache, "--set", "tta.doubtful_steps=3", "--set", 'tta.doubtful_models=["tiny"]']
        with mock.patch("fmatch_cli.matching.pipeline.map_distortions", return_value=[0.1, 0.2]):
            r = CliRunner().invoke(cli, args)
        self.assertEqual(r.exit_code, 0, r.output)
        self.assertIn("the trained weights' map kept (less distorted)", r.stderr)

    @pytest.mark.slow  # over 10 s: `pytest -m 'not slow'` skips it
    def test_cli_json_shows_the_rule_and_refuses_a_bad_value(self):
        out = os.path.join(self.tmp.name, "m.txt")
        base = [sys.executable, "-m", "fmatch_cli.cli", "match", self.files[0], self.files[0], "-o", out,
                "--model", self.model_path, "--cache-dir", self.cache, "-q"]
        r = subprocess.run(base + ["--json"], capture_output=True, text=True)
        self.assertEqual(r.returncode, 0, r.stderr)
        info = json.loads(r.stdout)
        # a sphere's map to itself is ambiguous (its symmetries), so the tiny model's is doubtful:
        # written as it is, with the warning (the model is not in tta.doubtful_models)
        self.assertLess(info["tta_confidence_first"], 0.5)
        self.assertEqual((info["tta"], info["tta_stop"], info["tta_steps"]), ("auto", "doubtful", 0))
        self.assertEqual(info["confidence"], info["tta_confidence_first"])
        r = subprocess.run(base + ["--json", "--set", "tta.doubtful_steps=3", "--set", 'tta.doubtful_models=["tiny"]'],
                           capture_output=True, text=True)
        self.assertEqual(r.returncode, 0, r.stderr)
        info = json.loads(r.stdout)
        self.assertEqual((info["tta"], info["tta_scope"], info["tta_steps"]), ("auto", "all", 3))
        r = subprocess.run(base + ["--tta", "often"], capture_output=True, text=True)
        self.assertEqual(r.returncode, 2)
        self.assertIn("expected 'auto' or a number of steps", r.stderr)


if __name__ == "__main__":
    unittest.main()
