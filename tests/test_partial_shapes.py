"""Partial shapes of a full mesh: plane cuts and geodesic holes are valid open meshes of the
asked share of the area, one piece, and the same for the same seed."""
import numpy as np
import pytest
import trimesh

from fmatch_cli.errors import InputError
from fmatch_cli.io.mesh import components, face_areas, unique_edges, validate
from fmatch_cli.train.partial_shapes import geodesic_holes, partial_shape, plane_cut

KEEP = {plane_cut: (0.5, 0.8), geodesic_holes: (0.6, 0.9)}


@pytest.fixture(scope="module")
def bumpy():
    """A closed sphere with bumps (642 vertices), not symmetric."""
    s = trimesh.creation.icosphere(subdivisions=3)
    v = s.vertices * np.array([1.3, 0.9, 1.0]) + 0.1 * np.sin(3 * s.vertices[:, [1, 2, 0]])
    return v, np.asarray(s.faces, np.int64)


@pytest.mark.parametrize("make", [plane_cut, geodesic_holes])
def test_a_partial_shape_is_one_open_piece_of_the_asked_area(bumpy, make):
    verts, faces = bumpy
    total = face_areas(verts, faces).sum()
    shares = []
    for seed in range(6):
        kept, f = make(verts, faces, np.random.default_rng(seed))
        m = len(kept)
        assert kept.dtype.kind == "i" and np.all(np.diff(kept) > 0) and kept.min() >= 0 and kept.max() < len(verts)
        assert f.shape[1] == 3 and f.min() >= 0 and f.max() == m - 1
        assert np.array_equal(np.unique(f), np.arange(m))                    # no unreferenced vertex
        edges, counts = unique_edges(f, m)
        assert components(m, edges)[0] == 1
        assert (counts == 1).any() and not (counts > 2).any()                # open, still manifold
        share = face_areas(verts[kept], f).sum() / total
        lo, hi = KEEP[make]
        assert lo <= share <= hi, share
        shares.append(share)
        mesh = validate("partial", verts[kept], f)                           # what training feeds on
        assert mesh.open_surface and mesh.n_components == 1 and mesh.n_vertices == m and not mesh.warnings
        # each partial face is a face of the full mesh
        full = {tuple(sorted(t)) for t in faces.tolist()}
        assert all(tuple(sorted(t)) in full for t in kept[f].tolist())
    assert len({round(s, 6) for s in shares}) > 3                            # the seeds give different shapes


@pytest.mark.parametrize("make", [plane_cut, geodesic_holes])
def test_the_same_seed_gives_the_same_shape(bumpy, make):
    verts, faces = bumpy
    a = make(verts, faces, np.random.default_rng(3))
    b = make(verts, faces, np.random.default_rng(3))
    c = make(verts, faces, np.random.default_rng(4))
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not (len(a[0]) == len(c[0]) and np.array_equal(a[0], c[0]))


def test_one_hole_removes_a_geodesic_disc(bumpy):
    """With one hole, the vertices left out are those within some radius of one vertex, along
    the edges: some lost vertex is nearer to all of them than to every kept vertex."""
    from scipy.sparse.csgraph import dijkstra

    from fmatch_cli.evaluate import edge_graph

    verts, faces = bumpy
    kept, _ = geodesic_holes(verts, faces, np.random.default_rng(1), n_holes=(1, 1))
    lost = np.setdiff1d(np.arange(len(verts)), kept)
    d = dijkstra(edge_graph(verts, faces), indices=lost)                    # (lost, n)
    assert (d[:, lost].max(axis=1) <= d[:, kept].min(axis=1)).any()
    # two holes are not one disc
    kept2, _ = geodesic_holes(verts, faces, np.random.default_rng(1), n_holes=(2, 2))
    lost2 = np.setdiff1d(np.arange(len(verts)), kept2)
    d2 = dijkstra(edge_graph(verts, faces), indices=lost2)
    assert not (d2[:, lost2].max(axis=1) <= d2[:, kept2].min(axis=1)).any()


def test_variants_alternate_cuts_and_holes_and_refuse_what_cannot_be_cut(bumpy):
    verts, faces = bumpy
    kinds = [partial_shape(verts, faces, np.random.default_rng(v), v)[2] for v in range(4)]
    assert kinds == ["cut", "holes", "cut", "holes"]
    with pytest.raises(InputError, match="connected piece"):
        plane_cut(verts, faces, np.random.default_rng(0), keep=(0.999, 0.9999))
    with pytest.raises(InputError, match="point clouds"):
        plane_cut(verts, np.zeros((0, 3), np.int64), np.random.default_rng(0))


def test_min_area_widens_both_kinds_downwards(bumpy):
    """partial_shape(min_area=a): cuts and holes keep a share of the area within (a, their own
    upper bound); small shares appear that the default range leaves out; None is the default."""
    verts, faces = bumpy
    total = face_areas(verts, faces).sum()
    shares = {"cut": [], "holes": []}
    for seed in range(12):
        for v in (0, 1):
            kept, f, kind = partial_shape(verts, faces, np.random.default_rng(seed), v, min_area=0.2)
            shares[kind].append(face_areas(verts[kept], f).sum() / total)
    assert 0.2 <= min(shares["cut"]) < 0.5 and max(shares["cut"]) <= 0.8
    assert 0.2 <= min(shares["holes"]) < 0.6 and max(shares["holes"]) <= 0.9
    same = [partial_shape(verts, faces, np.random.default_rng(5), 0, min_area=m)[0] for m in (None, 0.5)]
    assert np.array_equal(*same)  # 0.5 is the cuts' default lower bound
    for bad in (0.0, 0.8, 1.2):
        with pytest.raises(InputError, match="smallest share"):
            partial_shape(verts, faces, np.random.default_rng(0), 0, min_area=bad)


def test_hole_count_sets_how_many_holes_a_part_has(bumpy):
    """partial_shape(n_holes=(lo, hi)): more holes give more boundary loops; (1, 3) is the default."""
    from fmatch_cli.io.mesh import boundary_loops, unique_edges

    verts, faces = bumpy

    def loops(n_holes, seed):
        kept, f, kind = partial_shape(verts, faces, np.random.default_rng(seed), 1, n_holes=n_holes)
        assert kind == "holes"
        edges, counts = unique_edges(f, len(kept))
        return len(boundary_loops(verts[kept], edges, counts))

    one = [loops((1, 1), s) for s in range(6)]
    five = [loops((5, 5), s) for s in range(6)]
    assert max(one) == 1 and np.mean(five) > 2, (one, five)
    default = partial_shape(verts, faces, np.random.default_rng(3), 1)[0]
    assert np.array_equal(default, partial_shape(verts, faces, np.random.default_rng(3), 1, n_holes=(1, 3))[0])


def test_a_part_at_its_full_shapes_scale(bumpy):
    """ShapeOps.at_area: a part normalised to unit area, put back to `area` of its full shape:
    lengths by sqrt(area), eigenvalues by 1 / area; the gradients of the coordinate functions
    (unit tangent directions) do not change with scale, and the mass and basis are kept."""
    import torch

    from fmatch_cli.nn.diffusion_net import ShapeOps
    from fmatch_cli.spectral.basis import compute_spectral

    kept, faces = plane_cut(*bumpy, np.random.default_rng(0))
    ops = ShapeOps.from_shape(compute_spectral(validate("part", bumpy[0][kept], faces), 20))
    assert ops.at_area(1.0) is ops
    half = ops.at_area(0.5)
    assert torch.allclose(half.xyz, ops.xyz * 0.5 ** 0.5) and torch.allclose(half.evals, ops.evals * 2)
    for grad in ("grad_x", "grad_y"):
        g, g_half = getattr(ops, grad), getattr(half, grad)
        assert torch.allclose(torch.sparse.mm(g_half, half.xyz), torch.sparse.mm(g, ops.xyz), atol=1e-5)
    assert half.mass is ops.mass and half.evecs is ops.evecs and ops.xyz.abs().max() > 0


def test_processes_share_the_pools_spectra(tmp_path, monkeypatch):
    """partial_pool's shards (rank, world) together fill the cache with every part, each once,
    so the whole pool then reads back without computing anything."""
    from fmatch_cli.spectral import cache as cache_mod
    from fmatch_cli.io.mesh import load_mesh
    from fmatch_cli.train.trainer import partial_pool

    from test_train import write_spheres

    files = write_spheres(str(tmp_path))
    meshes, names = [load_mesh(f) for f in files], [f"s{i}" for i in range(len(files))]
    computed, compute = [], cache_mod.compute_spectral
    monkeypatch.setattr(cache_mod, "compute_spectral", lambda m, k: computed.append(m.n_vertices) or compute(m, k))
    cache = str(tmp_path / "cache")
    assert partial_pool(meshes, names, 20, 3, 0, cache, shard=(0, 2)) == [] and len(computed) == 5  # parts 0, 2, .. 8
    assert partial_pool(meshes, names, 20, 3, 0, cache, shard=(1, 2)) == [] and len(computed) == 9
    pool = partial_pool(meshes, names, 20, 3, 0, cache)
    assert len(computed) == 9 and [len(p) for p in pool] == [3, 3, 3]
