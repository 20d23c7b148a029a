"""Correspondence and ground-truth files: formats, validation, atomic writes."""
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fmatch_cli.errors import InputError
from fmatch_cli.io.map_files import (baryc_to_vertices, find_prediction, pair_output_name, read_baryc_gt,
                                read_labels, read_map, read_pairs, read_scalars, read_vertex_list,
                                write_map)


def _txt(tmp_path, text, name="m.txt"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def _one_line(exc):
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


# ----------------------------------------------------------------------------- maps


def test_read_map_txt_and_npy(tmp_path):
    p = _txt(tmp_path, "# a comment\n0\n2\n\n1  # trailing\n")
    assert read_map(p, 3, 3).tolist() == [0, 2, 1]
    q = str(tmp_path / "m.npy")
    np.save(q, np.array([2, 0, 1], np.int32))
    out = read_map(q, 3, 3)
    assert out.dtype == np.int64 and out.tolist() == [2, 0, 1]
    np.save(q, np.array([[2], [0], [1]], np.uint16))        # column vector is fine
    assert read_map(q, 3, 3).tolist() == [2, 0, 1]


def test_read_map_accepts_integral_floats(tmp_path):
    p = _txt(tmp_path, "0.0\n2.0000000e+00\n1\n")
    assert read_map(p, 3, 3).tolist() == [0, 2, 1]


@pytest.mark.parametrize("text, words", [
    ("0\n1\n", ["2 entries", "3 vertices"]),
    ("0\n1.5\n2\n", ["line 2", "non-integer"]),
    ("0\nabc\n2\n", ["line 2", "not a number"]),
    ("0\nnan\n2\n", ["line 2", "NaN"]),
    ("0\n3\n2\n", ["line 2", "out of range", "[0, 2]"]),
    ("0\n-1\n2\n", ["line 2", "out of range"]),
    ("0 1\n1\n2\n", ["line 1", "one value"]),
    ("\n# nothing\n", ["empty"]),
])
def test_read_map_errors(tmp_path, text, words):
    p = _txt(tmp_path, text)
    with pytest.raises(InputError) as e:
        read_map(p, 3, 3)
    msg = _one_line(e)
    assert p in msg
    for w in words:
        assert w in msg


def test_read_map_npy_errors(tmp_path):
    q = str(tmp_path / "m.npy")
    np.save(q, np.array([0, 1, None], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="pickled"):
        read_map(q, 3, 3)
    np.save(q, np.zeros((3, 2), np.int64))
    with pytest.raises(InputError, match="1-D"):
        read_map(q, 3, 3)
    np.save(q, np.array([0, np.nan, 1]))
    with pytest.raises(InputError, match="NaN"):
        read_map(q, 3, 3)
    np.save(q, np.array([0, 5, 1]))
    with pytest.raises(InputError, match="out of range"):
        read_map(q, 3, 3)
    (tmp_path / "bad.npy").write_bytes(b"not a numpy file at all")
    with pytest.raises(InputError, match="valid .npy"):
        read_map(str(tmp_path / "bad.npy"), 3, 3)
    with pytest.raises(InputError, match="no such file"):
        read_map(str(tmp_path / "missing.txt"), 3, 3)
    with pytest.raises(InputError, match="unsupported"):
        read_map(_txt(tmp_path, "0\n", "m.csv"), 1, 1)


def test_write_map_atomic_roundtrip(tmp_path):
    p2p = np.array([3, 1, 0, 2])
    for name in ("out.txt", "out.npy"):
        path = str(tmp_path / "sub" / name)
        write_map(path, p2p)
        assert read_map(path, 4, 4).tolist() == p2p.tolist()
    assert sorted(os.listdir(tmp_path / "sub")) == ["out.npy", "out.txt"]   # no temp files left


@settings(max_examples=25, deadline=None)
@given(st.lists(st.integers(0, 10 ** 6), min_size=1, max_size=50), st.sampled_from([".txt", ".npy"]))
def test_write_read_property(tmp_path_factory, values, ext):
    path = str(tmp_path_factory.mktemp("m") / ("x" + ext))
    write_map(path, np.array(values))
    assert read_map(path, len(values), 10 ** 6 + 1).tolist() == values


def test_pair_output_name_and_find(tmp_path):
    assert pair_output_name("tr_reg_080", "tr_reg_081") == "tr_reg_080__tr_reg_081.txt"
    assert pair_output_name("dir/a.off", "b.obj", "npy") == "a__b.npy"
    assert find_prediction(str(tmp_path), "a", "b") is None
    (tmp_path / "a__b.npy").write_bytes(b"")
    assert find_prediction(str(tmp_path), "a", "b").endswith("a__b.npy")
    (tmp_path / "a__b.txt").write_text("0\n")
    assert find_prediction(str(tmp_path), "a", "b").endswith("a__b.txt")


# ----------------------------------------------------------------------------- ground truth


def test_vts_is_one_based_txt_zero_based(tmp_path):
    vts = _txt(tmp_path, "1\n5\n3\n", "g.vts")
    txt = _txt(tmp_path, "0\n4\n2\n", "g.txt")
    assert read_vertex_list(vts, 5).tolist() == [0, 4, 2]
    assert read_vertex_list(txt, 5).tolist() == [0, 4, 2]
    with pytest.raises(InputError) as e:
        read_vertex_list(_txt(tmp_path, "0\n1\n", "z.vts"), 5)
    assert "1-based" in _one_line(e)
    with pytest.raises(InputError) as e:
        read_vertex_list(_txt(tmp_path, "1\n6\n", "o.vts"), 5)
    assert "[1, 5]" in _one_line(e)
    with pytest.raises(InputError, match="0-based"):
        read_vertex_list(_txt(tmp_path, "5\n", "o.txt"), 5)
    with pytest.raises(InputError, match="unsupported"):
        read_vertex_list(_txt(tmp_path, "5\n", "o.dat"), 5)


def test_baryc_gt(tmp_path):
    p = _txt(tmp_path, "1 0.7 0.2 0.1\n2 0.1 0.1 0.8\n", "p.baryc_gt")
    face, w = read_baryc_gt(p, n_partial=2, n_faces_full=2)
    assert face.tolist() == [0, 1] and w.shape == (2, 3)
    faces_full = np.array([[5, 6, 7], [1, 2, 3]])
    assert baryc_to_vertices(faces_full, face, w).tolist() == [5, 3]
    with pytest.raises(InputError, match="3 rows|2 rows"):
        read_baryc_gt(p, n_partial=3, n_faces_full=2)
    with pytest.raises(InputError, match="face 2 out of range"):
        read_baryc_gt(p, n_partial=2, n_faces_full=1)
    with pytest.raises(InputError, match="4 values"):
        read_baryc_gt(_txt(tmp_path, "1 0.5 0.5\n", "q.baryc_gt"))


def test_scalars_labels_pairs(tmp_path):
    assert read_scalars(_txt(tmp_path, "0.5\n-1e3\n"), 2).tolist() == [0.5, -1000.0]
    with pytest.raises(InputError, match="2 entries"):
        read_scalars(_txt(tmp_path, "0.5\n1\n", "s.txt"), 3)
    with pytest.raises(InputError, match="NaN"):
        read_scalars(_txt(tmp_path, "0.5\ninf\n", "s.txt"), 2)
    assert read_labels(_txt(tmp_path, "3\n-1\n", "l.txt"), 2).tolist() == [3, -1]
    with pytest.raises(InputError, match="non-integer"):
        read_labels(_txt(tmp_path, "3\n0.5\n", "l.txt"), 2)
    assert read_pairs(_txt(tmp_path, "a\tb\n\nc d\n", "p.txt")) == [("a", "b"), ("c", "d")]
    with pytest.raises(InputError, match="2 values"):
        read_pairs(_txt(tmp_path, "a b c\n", "p.txt"))
