"""pose: principal-axis frames of coordinate-input models, and matching that does not depend
on a file's axes with such a model."""
import json
import math
import os

import numpy as np
import pytest
import torch

from fmatch_cli.nn.checkpoint import save_checkpoint
from fmatch_cli.matching import Matcher
from fmatch_cli.settings import DEFAULTS

DEFAULT_DEFORM = DEFAULTS.pose.deform_stages
R0 = DEFAULTS.replace(**{"refine.start": 0})  # no refinement: faster
from fmatch_cli.io.mesh import load_mesh
from fmatch_cli.nn.diffusion_net import random_pose_jitter
from fmatch_cli.nn.model import FMatchModel
from fmatch_cli.geometry.pose import CANDIDATES, SIGNS, best_pose, posed, principal_frames, training_frame, uses_pose

from conftest import EXAMPLES, run_cli, write_mesh
from test_invariance import random_rotation

torch.set_num_threads(1)


def ellipsoid_points(n=2000, axes=(3.0, 2.0, 1.0), seed=0):
    """(n, 3) points on an ellipsoid with semi-axes along x, y, z, and equal weights."""
    g = torch.Generator().manual_seed(seed)
    p = torch.randn(n, 3, generator=g)
    p = p / p.norm(dim=1, keepdim=True) * torch.tensor(axes)
    return p, torch.ones(n)


def test_frames_are_the_four_proper_rotations_of_the_principal_axes():
    xyz, mass = ellipsoid_points()
    frames = principal_frames(xyz, mass)
    assert frames.shape == (4, 3, 3)
    for R in frames:
        assert torch.allclose(R.T @ R, torch.eye(3), atol=1e-5)
        assert abs(float(torch.det(R)) - 1) < 1e-5
        assert abs(float(R[0, 0])) > 0.99 and abs(float(R[1, 1])) > 0.99  # x longest, y second
    signs = sorted((round(float(R[0, 0])), round(float(R[1, 1]))) for R in frames)
    assert signs == sorted(SIGNS)


def test_training_frame_keeps_an_upright_shape_as_it_is():
    xyz, mass = ellipsoid_points()
    assert torch.allclose(training_frame(xyz, mass), torch.eye(3), atol=0.05)  # 2000 random points
    turned = xyz @ torch.tensor([[-1.0, 0, 0], [0, 1, 0], [0, 0, -1]])  # turned 180 degrees about y
    R = training_frame(turned, mass)
    assert float(R[1, 1]) > 0.99  # up stays up; the longest axis keeps the file's +x
    assert float(R[0, 0]) > 0.99


def test_frames_follow_a_rotation_of_the_shape():
    xyz, mass = ellipsoid_points()
    rot = torch.as_tensor(random_rotation(np.random.default_rng(3)), dtype=torch.float32)
    canon = {tuple(np.round((xyz @ R).numpy()[:5].ravel(), 3)) for R in principal_frames(xyz, mass)}
    moved = xyz @ rot.T
    canon_moved = {tuple(np.round((moved @ R).numpy()[:5].ravel(), 3)) for R in principal_frames(moved, mass)}
    assert canon == canon_moved  # the same four canonical coordinate sets, whatever the file's axes


def test_best_pose_picks_the_pair_of_frames_with_the_lowest_loss():
    xyz, mass = ellipsoid_points()

    class Ops:  # what best_pose and posed use of ShapeOps
        def __init__(self, xyz):
            self.xyz, self.mass = xyz, mass

    class Model:
        def features(self, ops):
            return ops.xyz

    frames = principal_frames(xyz, mass, CANDIDATES)  # up either way

    def loss_fn(model, F_a, F_b, o_a, o_b):  # lowest for A upside down and B upright
        return (F_a - xyz @ frames[1]).abs().mean() + (F_b - xyz @ frames[0]).abs().mean()

    o_a, o_b, loss, pose = best_pose(Model(), Ops(xyz), Ops(xyz), loss_fn)
    assert pose == (1, 0) and loss < 1e-5
    assert torch.allclose(o_a.xyz, xyz @ frames[1]) and torch.allclose(o_b.xyz, xyz @ frames[0])
    assert float((frames[1][:, 1] + frames[0][:, 1]).abs().max()) < 1e-6  # the same axis, up the other way


def test_best_pose_for_a_partial_a_tries_every_principal_axis_as_up():
    """any_up_a: A's candidates are the six axis_frames (B's stay the two CANDIDATES); a part
    whose up is its longest axis is found upright, which the two candidates cannot do."""
    from fmatch_cli.geometry.pose import axis_frames, up_name

    xyz, mass = ellipsoid_points()

    class Ops:
        def __init__(self, xyz):
            self.xyz, self.mass = xyz, mass

    class Model:
        def features(self, ops):
            return ops.xyz

    target = xyz @ axis_frames(xyz, mass, ups=[1])[0]  # up along -e_0, the longest axis

    def loss_fn(model, F_a, F_b, o_a, o_b):
        return (F_a - target).abs().mean()

    o_a, _, loss, pose = best_pose(Model(), Ops(xyz), Ops(xyz), loss_fn, any_up_a=True)
    assert pose[0] == 1 and up_name(pose[0]) == "-e0" and loss < 1e-5
    assert torch.allclose(o_a.xyz, target)
    assert best_pose(Model(), Ops(xyz), Ops(xyz), loss_fn)[2] > 0.1  # up either way along e_1 only


def test_posed_shares_the_operators_and_moves_only_the_coordinates():
    xyz, mass = ellipsoid_points()

    class Ops:
        pass

    ops = Ops()
    ops.xyz, ops.mass = xyz, mass
    R = principal_frames(xyz, mass)[1]
    out = posed(ops, R)
    assert out.mass is ops.mass and ops.xyz is xyz
    assert torch.allclose(out.xyz, xyz @ R)


def test_jitter_is_a_small_rotation_and_scaling():
    xyz, _ = ellipsoid_points()
    torch.manual_seed(0)
    for _ in range(20):
        out = random_pose_jitter(xyz, noise_std=0.0)
        M = torch.linalg.lstsq(xyz, out).solution  # out = xyz @ M, M = R^T diag(s)
        s = M.norm(dim=0)
        assert ((s > 0.9 - 1e-4) & (s < 1.1 + 1e-4)).all()
        R = (M / s).T
        up_tilt = math.degrees(math.acos(min(1.0, float(R[1, 1]))))
        assert up_tilt <= 10 * math.sqrt(2) + 0.5  # tilts of up to 10 degrees about x and z
    noisy = random_pose_jitter(xyz, turn=0.0, tilt=0.0, scale_range=(1.0, 1.0))
    assert 0 < float((noisy - xyz).abs().max()) <= 0.05 + 1e-6  # noise clipped at 0.05


@pytest.mark.slow  # over 10 s: `pytest -m 'not slow'` skips it
def test_a_canonical_pose_model_gives_the_same_map_in_any_orientation(tmp_path):
    """An (untrained) canonical-pose xyz model: the pair rotated at random, scaled and moved is
    matched exactly as the pair as stored, and the frames chosen are reported."""
    torch.manual_seed(0)
    model = FMatchModel(input_type="xyz", rotation="canonical", width=16, n_blocks=1, c_out=16, k_eig=16)
    assert uses_pose(model)
    path = str(tmp_path / "xyz.pt")
    save_checkpoint(path, model, 30)
    a, b = (os.path.join(EXAMPLES, f"human_{n}_3k.obj") for n in ("rest", "run01"))
    mesh_a, mesh_b = load_mesh(a), load_mesh(b)
    rng = np.random.default_rng(11)
    rot_a, rot_b = tmp_path / "a.obj", tmp_path / "b.obj"
    write_mesh(rot_a, mesh_a.vertices @ random_rotation(rng).T * 2.0 + 1.0, mesh_a.faces)
    write_mesh(rot_b, mesh_b.vertices @ random_rotation(rng).T * 0.5 - 3.0, mesh_b.faces)
    matcher = Matcher(path, tta=0, cache_dir=str(tmp_path / "cache"), settings=R0)
    plain, rotated = matcher.match(a, b), matcher.match(str(rot_a), str(rot_b))
    for res in (plain, rotated):  # the frames it matched in, as (sign of e_0, sign of e_1)
        assert tuple(res.info["pose"]["a"]) in CANDIDATES and tuple(res.info["pose"]["b"]) in CANDIDATES
        assert res.info["coord_weight"] == 1.0  # the coordinate prior, in the canonical frames
        assert res.info["deform"] == [list(st) for st in DEFAULT_DEFORM]  # and the deformation refinement
    assert np.mean(plain.p2p_ab == rotated.p2p_ab) > 0.99
    off = Matcher(path, tta=0, cache_dir=str(tmp_path / "cache"), settings=R0.replace(**{"pose.coord_weight": 0.0})).match(a, b)
    assert off.info["coord_weight"] == 0.0 and off.info["deform"] == []  # it needs the prior
    assert Matcher(path, tta=0, cache_dir=str(tmp_path / "cache"), settings=R0.replace(**{"pose.deform": False})).match(a, b).info["deform"] == []
    for flag, stages in (("--deform", [list(st) for st in DEFAULT_DEFORM]), ("--no-deform", [])):
        code, out, err = run_cli("match", a, b, "-o", str(tmp_path / "m.txt"), "--model", path, "--tta", "0",
                                 "--refine", "0", "--cache-dir", str(tmp_path / "cache"), "--json", "-q", flag)
        assert code == 0, err
        assert json.loads(out)["deform"] == stages
    # a partial A with every principal axis as a candidate up: reported as the axis it took
    anyup = Matcher(path, tta=0, cache_dir=str(tmp_path / "cache"), settings=R0.replace(**{"pose.partial_any_up": True}))
    part = anyup.match(a, b, partial=True, coverage=False)
    assert part.info["pose"]["a_up"] in {s + f"e{i}" for s in "+-" for i in range(3)}
    assert tuple(part.info["pose"]["b"]) in CANDIDATES
    part = Matcher(path, tta=0, cache_dir=str(tmp_path / "cache"), settings=R0).match(a, b, partial=True, coverage=False)
    assert "a_up" not in part.info["pose"]
    assert part.info["deform"] == []  # full pairs only
    assert set(part.info["rigid"]) == {"residual", "start", "used"}  # the rigid registration of a part
    for flags in (["--rigid"], ["--no-rigid"], ["--rigid", "--no-anchored"]):
        code, out, err = run_cli("match", a, b, "-o", str(tmp_path / "m.txt"), "--model", path, "--tta", "0",
                                 "--refine", "0", "--cache-dir", str(tmp_path / "cache"), "--json", "-q",
                                 "--partial", *flags)
        assert code == 0, err
        got = json.loads(out)
        assert ("rigid" in got) == (flags[0] == "--rigid")
        # a part the rigid fit does not place gets the anchored map's report, unless --no-anchored
        assert ("anchored" in got) == (flags == ["--rigid"] and not got["rigid"]["used"])
        if "anchored" in got:
            assert set(got["anchored"]) == {"piece", "anchors", "search", "residual", "spread", "distortion",
                                            "distortion_before", "orientation", "used"}
            assert got["anchored"]["search"] in ("starts", "positions")


def test_axis_frames_offer_every_principal_axis_as_up():
    """A partial shape's principal axes need not keep the full shape's order: each of the six
    signed axes is a candidate for up, and the frames follow a rotation of the shape."""
    from fmatch_cli.geometry.pose import axis_frames

    xyz, mass = ellipsoid_points()
    frames = axis_frames(xyz, mass)
    assert frames.shape == (6, 3, 3)
    for R in frames:
        assert torch.allclose(R.T @ R, torch.eye(3), atol=1e-5) and abs(float(torch.det(R)) - 1) < 1e-5
    ups = {tuple(np.round(R[:, 1].numpy()).astype(int)) for R in frames}
    assert ups == {(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)}
    rot = torch.as_tensor(random_rotation(np.random.default_rng(5)), dtype=torch.float32)
    moved_ups = torch.stack([R[:, 1] for R in axis_frames(xyz @ rot.T, mass)])
    expected = torch.stack([rot @ R[:, 1] for R in frames])
    dist = (moved_ups[:, None] - expected[None]).norm(dim=2)  # the same six ups (eigh's signs are free)
    assert float(dist.min(1).values.max()) < 1e-3 and float(dist.min(0).values.max()) < 1e-3


def test_training_frame_of_a_part_keeps_it_upright_when_its_axes_change_order():
    """Cut an upright ellipsoid so that its up axis becomes the longest: the 4 principal
    frames no longer contain the upright one, the any-axis candidates do."""
    xyz, mass = ellipsoid_points(axes=(3.0, 2.0, 1.0))
    part = xyz[xyz[:, 0].abs() < 0.6]  # a slice across x: y (2) is now longer than x
    m = torch.ones(len(part))
    assert float(training_frame(part, m)[1, 1]) < 0.5           # up lands on another axis
    R = training_frame(part, m, any_up=True)
    assert float(R[1, 1]) > 0.99 and float(torch.det(R)) > 0.99


def _ellipsoid_ops(tmp_path, k=30):
    """ShapeOps and faces of an icosphere stretched to semi-axes 2, 1, 0.6 (x long, y up)."""
    from conftest import icosphere
    from fmatch_cli.nn.diffusion_net import ShapeOps
    from fmatch_cli.spectral.preprocess import load_shape

    v, f = icosphere(3)
    path = os.path.join(str(tmp_path), "ellipsoid.off")
    write_mesh(path, v * np.array([2.0, 1.0, 0.6]), f)
    _, shape, _ = load_shape(path, k)
    return ShapeOps.from_shape(shape), shape


def _swapped_end_features(xyz, tip: float = 0.6):
    """(n, 16) smooth features of the points (n, 3), and the same with the two ends beyond |x| >
    tip * max |x| swapped (each end's features those of the other end's half-turned points): B's front
    looks like A's back, the failure of features that do not tell front from hind legs."""
    half = torch.tensor([-1.0, 1.0, -1.0])
    W = torch.randn(9, 16, generator=torch.Generator().manual_seed(0))
    f = lambda p: torch.tanh(torch.cat([p, p * p, p[:, :1] * p[:, 1:], p[:, 1:2] * p[:, 2:]], 1) @ W)  # noqa: E731
    F = f(xyz)
    ends = xyz[:, 0].abs() > tip * xyz[:, 0].abs().max()
    F_swapped = torch.where(ends[:, None], f(xyz * half), F)
    return F, F_swapped


def test_heading_aligned_turns_a_to_the_heading_the_map_shows():
    from fmatch_cli.matching.network_map import heading_aligned

    pts, mass = ellipsoid_points()
    ident = torch.arange(pts.shape[0])
    half = torch.tensor([-1.0, 1.0, -1.0])
    assert torch.equal(heading_aligned(pts, pts, mass, ident), pts)       # same heading: kept
    turned = pts * half                                                    # A faces the other way
    assert torch.allclose(heading_aligned(turned, pts, mass, ident), pts)  # turned back
    moved = turned + torch.tensor([0.5, -0.2, 0.1])                        # a part, centred on itself
    assert torch.allclose(heading_aligned(moved, pts, mass, ident, shift=True), pts, atol=1e-5)


def test_coordinates_keep_front_and_back_apart_where_features_confuse_them(tmp_path):
    """Features that swap the two ends send them to the wrong end in the feature search; with
    the coordinates, A turned to B's heading by that map, the search keeps them apart, also when
    A faces the other way; and the refined map is no worse for them."""
    from fmatch_cli.evaluate import geodesic_errors
    from fmatch_cli.matching.network_map import network_p2p

    ops, shape = _ellipsoid_ops(tmp_path)
    ident = np.arange(ops.n)
    err = lambda p: geodesic_errors(shape.vertices, shape.faces, p.numpy(), ident, ident).mean() * 100  # noqa: E731
    F_a, F_b = _swapped_end_features(ops.xyz)
    turned = posed(ops, torch.diag(torch.tensor([-1.0, 1.0, -1.0])))   # the same shape, half turned
    with torch.no_grad():
        plain = network_p2p(F_a, F_b, ops, ops, shape.faces, refine=0)[0]
        prior = network_p2p(F_a, F_b, ops, ops, shape.faces, refine=0, coord_weight=1.0)[0]
        prior_turned = network_p2p(F_a, F_b, turned, ops, shape.faces, refine=0, coord_weight=1.0)[0]
        opts = dict(faces_a=shape.faces, refine=10, step=10)
        refined = network_p2p(F_a, F_b, ops, ops, shape.faces, **opts)[0]
        refined_prior = network_p2p(F_a, F_b, ops, ops, shape.faces, coord_weight=1.0, **opts)[0]
    assert err(plain) > 20.0, err(plain)  # the features alone: the ends swapped
    assert err(prior) < 0.2 * err(plain), (err(prior), err(plain))
    assert err(prior_turned) < 0.2 * err(plain), (err(prior_turned), err(plain))
    assert err(refined_prior) <= err(refined) + 0.5, (err(refined_prior), err(refined))
