"""transfer: coloured PLYs through a map, labels/scalars, PNG, and clean failure."""
import os

import numpy as np
import pytest
import trimesh

from conftest import coloured, png_pixels
from fmatch_cli.cli import main
from fmatch_cli.io.map_files import write_map
from fmatch_cli.io.mesh import load_mesh
from fmatch_cli.outputs.transfer import label_colors, ply_bytes, reference_colors

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
A = os.path.join(REPO, "examples", "meshes", "human_rest_3k.obj")
B = os.path.join(REPO, "examples", "meshes", "human_run01_3k.obj")


def run(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    out = capsys.readouterr()
    return e.value.code, out.out, out.err


@pytest.fixture(scope="module")
def n():
    return load_mesh(B).n_original


def _colors(path):
    m = trimesh.load(path, process=False)
    return m, np.asarray(m.visual.vertex_colors)[:, :3]


def test_ply_writer_roundtrip(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.5]])
    f = np.array([[0, 1, 2], [0, 1, 3]])
    c = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30]], np.uint8)
    data = ply_bytes(v, f, c)
    assert data.startswith(b"ply\nformat binary_little_endian 1.0\n")
    p = tmp_path / "t.ply"
    p.write_bytes(data)
    m, col = _colors(str(p))
    np.testing.assert_allclose(m.vertices, v)
    assert m.faces.tolist() == f.tolist()
    assert col.tolist() == c.tolist()


def test_colour_helpers_are_smooth_and_distinct():
    v = load_mesh(B).vertices
    c = reference_colors(v).astype(float)
    assert c.shape == (len(v), 3) and c.std(axis=0).min() > 10
    lab = label_colors(np.array([5, 5, 7, 9, 7]))
    assert (lab[0] == lab[1]).all() and len({tuple(x) for x in lab}) == 3
    assert len({tuple(x) for x in label_colors(np.arange(40))}) == 40


def test_transfer_cli_colours_through_the_map(tmp_path, n, capsys):
    p2p = np.random.default_rng(0).permutation(n)
    corr = str(tmp_path / "map.npy")
    write_map(corr, p2p)
    out = tmp_path / "out"
    code, stdout, err = run(["transfer", A, B, corr, "--out-dir", str(out), "--png"], capsys)
    assert code == 0, err
    assert sorted(os.listdir(out)) == ["a_human_rest_3k.ply", "b_human_run01_3k.ply", "pair.png"]
    mb, cb = _colors(str(out / "b_human_run01_3k.ply"))
    ma, ca = _colors(str(out / "a_human_rest_3k.ply"))
    assert len(cb) == len(mb.vertices) == n and len(ca) == len(ma.vertices) == n
    assert np.array_equal(ca, cb[p2p])
    np.testing.assert_allclose(ma.vertices, load_mesh(A).vertices, atol=1e-5)
    px = png_pixels(out / "pair.png")
    assert px.shape[1] > px.shape[0]  # four panels side by side
    quarters = np.array_split(np.arange(px.shape[1]), 4)
    for q in quarters:  # each panel draws its shape in colour on the white background
        assert coloured(px[:, q]).mean() > 0.02, coloured(px[:, q]).mean()
    # A is coloured through the map: its front view shows B's colours (their set, not grey)
    front_a, front_b = px[:, quarters[0]][coloured(px[:, quarters[0]])], px[:, quarters[2]][coloured(px[:, quarters[2]])]
    assert len(np.unique((front_a * 15).round(), axis=0)) > 20
    assert np.abs(front_a.mean(0) - front_b.mean(0)).max() < 0.15


def test_transfer_out_deprecated_alias(tmp_path, n, capsys):
    corr = str(tmp_path / "map.txt")
    write_map(corr, np.arange(n))
    code, _, err = run(["transfer", A, B, corr, "-o", str(tmp_path / "old")], capsys)
    assert code == 0 and "-o/--out" in err and "deprecated" in err and "--out-dir" in err, err
    assert sorted(os.listdir(tmp_path / "old")) == ["a_human_rest_3k.ply", "b_human_run01_3k.ply"]
    code, _, err = run(["transfer", A, B, corr, "-o", str(tmp_path / "x"), "--out-dir", str(tmp_path / "y")], capsys)
    assert code == 2 and "--out-dir only" in err
    code, _, err = run(["transfer", A, B, corr], capsys)
    assert code == 2 and "--out-dir" in err


def test_transfer_labels_and_scalars(tmp_path, n, capsys):
    p2p = np.arange(n)[::-1].copy()
    corr = str(tmp_path / "map.txt")
    write_map(corr, p2p)
    labels = np.arange(n) % 4
    (tmp_path / "lab.txt").write_text("".join(f"{x}\n" for x in labels))
    code, _, err = run(["transfer", A, B, corr, "--out-dir", str(tmp_path / "l"), "--labels", str(tmp_path / "lab.txt")],
                       capsys)
    assert code == 0, err
    moved = np.loadtxt(tmp_path / "l" / "a_human_rest_3k_labels.txt", dtype=int)
    assert np.array_equal(moved, labels[p2p])
    _, ca = _colors(str(tmp_path / "l" / "a_human_rest_3k.ply"))
    assert len({tuple(x) for x in ca}) == 4
    vals = np.linspace(-1, 1, n)
    (tmp_path / "s.txt").write_text("".join(f"{x}\n" for x in vals))
    code, _, err = run(["transfer", A, B, corr, "--out-dir", str(tmp_path / "s"), "--scalar", str(tmp_path / "s.txt")],
                       capsys)
    assert code == 0, err
    np.testing.assert_allclose(np.loadtxt(tmp_path / "s" / "a_human_rest_3k_scalar.txt"), vals[p2p], atol=1e-8)


@pytest.mark.parametrize("content, words", [
    ("0\n1\n2\n", "3 entries"),
    (None, "out of range"),
])
def test_bad_map_exit_3_and_no_output(tmp_path, n, capsys, content, words):
    corr = tmp_path / "map.txt"
    corr.write_text(content if content is not None else "".join(f"{i}\n" for i in range(1, n + 1)))
    out = tmp_path / "out"
    code, _, err = run(["transfer", A, B, str(corr), "--out-dir", str(out), "--png"], capsys)
    assert code == 3
    assert err.count("\n") == 1 and words in err
    assert not out.exists()


def test_bad_label_file_leaves_nothing(tmp_path, n, capsys):
    corr = str(tmp_path / "map.txt")
    write_map(corr, np.arange(n))
    (tmp_path / "lab.txt").write_text("1\n2\n")
    out = tmp_path / "out"
    out.mkdir()
    code, _, err = run(["transfer", A, B, corr, "--out-dir", str(out), "--labels", str(tmp_path / "lab.txt")], capsys)
    assert code == 3 and "label file" in err
    assert os.listdir(out) == []
