"""The default matcher does not depend on a file's axes, scale or position: both shapes of a
pair rotated at random (and scaled, moved) give the same error as the pair as stored."""
import os

import numpy as np
import torch

from fmatch_cli.evaluate import geodesic_errors
from fmatch_cli.matching import Matcher
from fmatch_cli.io.mesh import load_mesh
from fmatch_cli.geometry.rigid import random_rotation

from conftest import EXAMPLES, write_mesh

torch.set_num_threads(1)


def test_error_does_not_depend_on_orientation(tmp_path):
    a, b = (os.path.join(EXAMPLES, f"human_{n}_3k.obj") for n in ("rest", "run01"))
    mesh_a, mesh_b = load_mesh(a), load_mesh(b)
    same = np.arange(mesh_a.n_original)  # the example poses share one vertex order
    matcher = Matcher(tta=0, cache_dir=str(tmp_path / "cache"))

    def error(path_a, path_b):
        m = load_mesh(path_b)
        return geodesic_errors(m.vertices, m.faces, matcher.match(path_a, path_b).p2p_ab, same, same).mean()

    rng = np.random.default_rng(7)
    rot_a, rot_b = tmp_path / "a.obj", tmp_path / "b.obj"
    write_mesh(rot_a, mesh_a.vertices @ random_rotation(rng).T * 3.0 + 1.0, mesh_a.faces)
    write_mesh(rot_b, mesh_b.vertices @ random_rotation(rng).T * 0.5 - 2.0, mesh_b.faces)
    plain, rotated = error(a, b), error(str(rot_a), str(rot_b))
    assert plain < 0.01  # a good map to begin with (x100: under 1)
    assert rotated <= 1.1 * plain
