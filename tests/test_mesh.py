"""Mesh readers (OFF, OBJ, PLY, STL, glTF/GLB), validation and repairs."""
import os

import numpy as np
import pytest

from conftest import grid, icosphere, write_bytes, write_mesh
from fmatch_cli.errors import InputError
from fmatch_cli.io.mesh import MESH_EXTENSIONS, components, fan_triangulate, find_meshes, load_mesh, validate

V4 = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.5]], float)


@pytest.mark.parametrize("fmt", [".off", ".obj", ".ply", "ply-binary", "ply-binary-be"])
def test_round_trip_keeps_vertex_order(tmp_path, sphere, fmt):
    v, f = sphere
    rng = np.random.default_rng(1)
    perm = rng.permutation(len(v))  # a vertex order no reader could guess
    inv = np.argsort(perm)
    v2, f2 = v[perm], inv[f]
    ext = ".ply" if fmt.startswith("ply") else fmt
    path = write_mesh(tmp_path / f"s{ext}", v2, f2, fmt=None if fmt == ext else fmt)
    m = load_mesh(path)
    tol = 1e-6 if "binary" in fmt else 0
    np.testing.assert_allclose(m.vertices, v2, atol=tol)
    np.testing.assert_array_equal(m.faces, f2)
    np.testing.assert_array_equal(m.kept, np.arange(len(v)))
    assert m.warnings == [] and not m.non_manifold and m.n_components == 1


@pytest.mark.parametrize("fmt", [".stl", "stl-binary"])
def test_stl_corners_are_welded_in_order_of_appearance(tmp_path, sphere, fmt):
    v, f = sphere
    path = write_mesh(tmp_path / "s.stl", v, f, fmt=None if fmt == ".stl" else fmt)
    m = load_mesh(path)
    assert m.n_vertices == len(v) and len(m.faces) == len(f)
    first = np.unique(f.ravel(), return_index=True)[1]
    order = f.ravel()[np.sort(first)]  # original vertices in order of first use
    np.testing.assert_allclose(m.vertices, v[order], atol=1e-6)
    np.testing.assert_allclose(m.vertices[m.faces], v[f], atol=1e-6)


def test_off_crlf_comments_counts_on_header_colour_columns(tmp_path):
    text = ("OFF 4 2 0 # counts here\r\n# a comment line\r\n\r\n0 0 0 255 0 0\r\n1 0 0 255 0 0\r\n"
            "1 1 0 255 0 0\r\n0 1 0.5 255 0 0   # trailing\r\n3 0 1 2 0.5 0.5 0.5\r\n3 0 2 3\r\n")
    m = load_mesh(write_bytes(tmp_path / "a.off", text))
    np.testing.assert_allclose(m.vertices, V4)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3]])
    coff = "COFF\n4 1 0\n" + "".join("%g %g %g 1 1 1 1\n" % tuple(x) for x in V4) + "4 0 1 2 3\n"
    m = load_mesh(write_bytes(tmp_path / "b.off", coff))
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3]])  # quad as a fan


def test_obj_quads_slashes_negative_indices_and_other_lines(tmp_path):
    text = ("# comment\nmtllib x.mtl\no thing\nv 0 0 0\nv 1 0 0 1.0\nv 1 1 0\nv 0 1 0.5 0.2 0.3 0.4\n"
            "vt 0 0\nvn 0 0 1\ns off\ng grp\nusemtl m\nf 1/1/1 2/1/1 3//1 4\nf\t-4 -2 -1\n")
    m = load_mesh(write_bytes(tmp_path / "a.obj", text))
    np.testing.assert_allclose(m.vertices, V4)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3]])  # -4 -2 -1 duplicates (0 2 3)
    assert any("duplicate" in w for w in m.warnings)


def test_ply_polygons_of_mixed_size(tmp_path):
    v = np.vstack([V4, [[0.5, 0.5, 1]]])
    for fmt in (None, "ply-binary"):
        path = write_mesh(tmp_path / "m.ply", v, [[0, 1, 2, 3], [0, 1, 4]], fmt=fmt)
        m = load_mesh(path)
        np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [0, 1, 4]])


def test_fan_triangulation():
    tris = fan_triangulate([3, 5, 4], [0, 1, 2, 10, 11, 12, 13, 14, 20, 21, 22, 23])
    np.testing.assert_array_equal(tris, [[0, 1, 2], [10, 11, 12], [10, 12, 13], [10, 13, 14],
                                         [20, 21, 22], [20, 22, 23]])


@pytest.mark.parametrize("ext", [".off", ".obj", ".ply"])
def test_vertices_only_is_a_point_cloud(tmp_path, sphere, ext):
    v, _ = sphere
    m = load_mesh(write_mesh(tmp_path / f"p{ext}", v, []))
    assert m.is_point_cloud and m.needs_robust_laplacian and m.n_vertices == len(v)
    np.testing.assert_allclose(m.vertices, v)


def test_point_cloud_duplicates_are_merged(tmp_path, sphere):
    v, _ = sphere
    v2 = np.vstack([v, v[:5]])
    m = load_mesh(write_mesh(tmp_path / "p.off", v2, []))
    assert m.n_vertices == len(v) and m.n_original == len(v2)
    np.testing.assert_array_equal(m.to_cleaned[len(v):], np.arange(5))
    assert any("duplicate points" in w for w in m.warnings)


def test_repairs_are_reported_and_indices_map_back(tmp_path, sphere):
    v, f = sphere
    extra = np.array([[5.0, 5, 5], [0.0, 0, 1.001]])  # two vertices no face uses
    v2 = np.vstack([v[:10], extra, v[10:]])  # in the middle of the file
    f2 = np.where(f >= 10, f + 2, f)
    f3 = np.vstack([f2, f2[:3], [[0, 0, 1]], [[0, 1, 1]]])  # 3 duplicates, 2 degenerate
    m = load_mesh(write_mesh(tmp_path / "r.obj", v2, f3))
    text = " | ".join(m.warnings)
    assert "removed 2 unreferenced vertices" in text
    assert "removed 3 duplicate faces" in text and "2 degenerate" in text
    assert m.n_vertices == len(v) and m.n_original == len(v2) and len(m.faces) == len(f)
    np.testing.assert_array_equal(m.kept, np.r_[0:10, 12:len(v2)])
    # kept vertices map to themselves; lost ones to the nearest kept vertex
    np.testing.assert_array_equal(m.to_cleaned[m.kept], np.arange(m.n_vertices))
    near = np.argmin(np.linalg.norm(m.vertices - extra[1], axis=1))
    assert m.to_cleaned[11] == near


def test_zero_area_faces_removed(tmp_path):
    v = np.vstack([V4, [[2, 0, 0]]])  # vertex 4 collinear with 0 and 1
    m = load_mesh(write_mesh(tmp_path / "z.off", v, [[0, 1, 2], [0, 2, 3], [0, 1, 4]]))
    assert len(m.faces) == 2 and m.n_vertices == 4
    assert any("degenerate" in w for w in m.warnings) and any("unreferenced" in w for w in m.warnings)


def test_disconnected_pieces_are_supported_and_reported(tmp_path):
    v1, f1 = icosphere(1)
    v2, f2 = icosphere(2)
    v = np.vstack([v1, v2 + 3])
    f = np.vstack([f1, f2 + len(v1)])
    m = load_mesh(write_mesh(tmp_path / "two.off", v, f))
    assert m.n_components == 2 and not m.needs_robust_laplacian
    assert any("2 disconnected pieces" in w for w in m.warnings)


def test_non_manifold_edge_uses_robust_laplacian(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]], float)
    m = load_mesh(write_mesh(tmp_path / "nm.obj", v, [[0, 1, 2], [0, 1, 3], [0, 1, 4]]))
    assert m.non_manifold and m.needs_robust_laplacian
    assert any("non-manifold" in w for w in m.warnings)


def test_validate_rejects(tmp_path):
    v, f = grid(4, 4)
    with pytest.raises(InputError, match="NaN or infinite"):
        validate("x.off", np.where(np.arange(48).reshape(16, 3) == 7, np.nan, v), f)
    with pytest.raises(InputError, match="negative face index"):
        validate("x.off", v, np.where(f == 3, -1, f))
    with pytest.raises(InputError, match="out of range"):
        validate("x.off", v, np.where(f == 3, 16, f))
    with pytest.raises(InputError, match="degenerate"):
        validate("x.off", v * [1, 0, 0], f)
    with pytest.raises(InputError, match="at least 100"):
        validate("x.off", v, f, min_vertices=100)
    with pytest.raises(InputError, match="too large"):
        validate("x.off", v * 1e200, f)
    with pytest.raises(InputError, match="on a line"):
        validate("x.off", v * [1, 0, 0], np.zeros((0, 3), int))


def test_example_meshes_load(example_paths):
    for p in example_paths:
        m = load_mesh(p)
        assert m.n_vertices > 2000 and len(m.faces) > 4000 and m.n_components == 1
        assert not m.needs_robust_laplacian and m.warnings == []


def test_find_meshes(tmp_path, sphere):
    for name in ["b.off", "a.OBJ", "c.ply", "d.stl", "e.glb", "f.gltf", "notes.txt"]:
        write_bytes(tmp_path / name, "x")
    os.makedirs(tmp_path / "sub.off")
    got = find_meshes([tmp_path, "other.obj"])
    assert [os.path.basename(p) for p in got] == ["a.OBJ", "b.off", "c.ply", "d.stl", "e.glb", "f.gltf", "sub.off",
                                                  "other.obj"]
    assert set(MESH_EXTENSIONS) == {".off", ".obj", ".ply", ".stl", ".glb", ".gltf"}


@pytest.mark.parametrize("ext", [".glb", ".gltf"])
def test_gltf_through_trimesh_keeps_vertex_order(tmp_path, sphere, ext):
    """glTF/GLB is read by trimesh with process=False: the buffer's vertex order, duplicate and
    unreferenced vertices kept (validate reports them), as the own readers do."""
    import trimesh

    v, f = sphere
    perm = np.random.default_rng(2).permutation(len(v))
    inv = np.argsort(perm)
    v2 = np.vstack([v[perm], [[5.0, 5.0, 5.0]]])  # one unreferenced vertex at the end
    path = str(tmp_path / f"s{ext}")
    trimesh.Trimesh(v2, inv[f], process=False).export(path)
    m = load_mesh(path)
    assert m.n_original == len(v2)
    np.testing.assert_allclose(m.vertices, v2[:-1], atol=1e-6)  # float32 buffers
    np.testing.assert_array_equal(m.faces, inv[f])
    assert any("1 unreferenced" in w for w in m.warnings)


def test_boundary_loops_and_the_longest_relative_to_the_area():
    """A unit square's boundary is one loop of length 4 (area 1: longest_boundary 4); a closed
    sphere has none; two holes are two loops."""
    from conftest import grid, icosphere
    from fmatch_cli.io.mesh import boundary_loops, unique_edges, validate

    v, f = grid(5, 5)
    loops = boundary_loops(v, *unique_edges(f, len(v)))
    assert np.allclose(loops, [4.0]) and np.isclose(validate("square", v, f).longest_boundary, 4.0)
    v, f = icosphere(2)
    assert validate("sphere", v, f).longest_boundary == 0.0
    holes = f[~np.isin(f, [0, 100]).any(1)]
    assert len(boundary_loops(v, *unique_edges(holes, len(v)))) == 2



def test_components_match_scipy():
    """components: the same count and labels as scipy's connected_components (labels in order of
    each piece's lowest vertex), on random graphs with isolated vertices, loops and repeated edges."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    rng = np.random.default_rng(0)
    for n, n_edges in [(1, 0), (5, 0), (7, 3), (50, 30), (200, 150), (300, 900)]:
        edges = rng.integers(0, n, (n_edges, 2))
        g = sp.coo_matrix((np.ones(n_edges), (edges[:, 0], edges[:, 1])), shape=(n, n))
        count, labels = components(n, edges)
        ref_count, ref_labels = connected_components(g, directed=False)
        assert count == ref_count and np.array_equal(labels, ref_labels), (n, n_edges)
    n = 5000  # one long path, its edges shuffled: many hooking rounds
    path = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)[rng.permutation(n - 1)]
    count, labels = components(n, path)
    assert count == 1 and not labels.any()
