"""geometry/: the edge graph (meshes and point clouds) and farthest-point sampling."""
import numpy as np
from scipy.sparse.csgraph import dijkstra

from conftest import grid, icosphere
from fmatch_cli.geometry.graphs import edge_graph
from fmatch_cli.geometry.sampling import farthest_points


def test_edge_graph_of_a_mesh_has_each_edge_once_both_ways_by_length():
    v, f = grid(4, 3)
    G = edge_graph(v, f)
    assert (G != G.T).nnz == 0
    edges = {tuple(sorted(e)) for t in f for e in ((t[0], t[1]), (t[1], t[2]), (t[0], t[2]))}
    assert G.nnz == 2 * len(edges)
    i, j = next(iter(edges))
    assert np.isclose(G[i, j], np.linalg.norm(v[i] - v[j]))


def test_edge_graph_keeps_coincident_vertices_connected():
    v, f = grid(3, 3)
    v = np.vstack([v, v[:1]])                       # a copy of vertex 0 ...
    f = np.vstack([f, [[len(v) - 1, 1, 3]]])        # ... in a face of its own
    D = dijkstra(edge_graph(v, f), indices=[len(v) - 1])
    assert np.isfinite(D).all() and D[0, 1] > 0


def test_edge_graph_of_a_point_cloud_joins_nearest_neighbours():
    v = icosphere(2)[0]
    G = edge_graph(v, np.zeros((0, 3), dtype=np.int64), neighbours=6)
    assert (G != G.T).nnz == 0 and (G.getnnz(axis=1) >= 6).all()
    assert np.isfinite(dijkstra(G, indices=[0])).all()  # one connected piece


def test_farthest_points_spread_over_the_shape():
    v = icosphere(3)[0]
    idx = farthest_points(v, 12, seed=0)
    assert len(set(idx.tolist())) == 12
    d = np.linalg.norm(v[idx][:, None] - v[idx][None], axis=-1) + np.eye(12) * 9
    assert d.min() > 0.8                             # 12 points on a unit sphere: none close together
    np.testing.assert_array_equal(idx, farthest_points(v, 12, seed=0))
    assert len(farthest_points(v, 10 ** 6)) == len(v)


def test_enclosed_volume_tells_the_winding_and_outward_turns_an_inward_shape():
    from fmatch_cli.geometry.orientation import enclosed_volume, outward
    from fmatch_cli.io.mesh import validate

    v, f = icosphere(3)
    assert np.isclose(enclosed_volume(v, f), (4 / 3 * np.pi) / (4 * np.pi) ** 1.5, rtol=0.02)  # 0.094
    assert np.isclose(enclosed_volume(v, f[:, ::-1]), -enclosed_volume(v, f))
    gv, gf = grid(6, 6)
    assert abs(enclosed_volume(gv, gf)) < 1e-12                     # a flat patch: no side to tell
    inward = validate("inward", v, f[:, ::-1])
    fixed = outward(inward)
    np.testing.assert_array_equal(fixed.faces, f)
    assert fixed.warnings and "wound inward" in fixed.warnings[-1]
    for kept in (validate("outward", v, f), validate("flat", gv, gf), validate("flat, turned", gv, gf[:, ::-1])):
        assert outward(kept) is kept
    # an open part has no inside to tell: half the sphere wound inward is left as it is
    half = f[v[f].mean(1)[:, 2] < 0]
    part = validate("half", v, half[:, ::-1])
    assert enclosed_volume(part.vertices, part.faces) < -0.002 and outward(part) is part
