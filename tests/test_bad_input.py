"""The bad-mesh matrix: every bad mesh file gives one clear line naming it and exit code 3
through every command that reads meshes, with nothing left behind; the readers never raise
anything but InputError (property tests on random, truncated and corrupted files)."""
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import icosphere, off_text, ply_binary, ply_text, run_cli, stl_binary, stl_text, obj_text
from fmatch_cli.errors import InputError
from fmatch_cli.io.mesh import load_mesh

V, F = icosphere(1)  # 42 vertices
TRI = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
PLY_HEAD = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            "element face 1\nproperty list uchar int vertex_indices\nend_header\n")
_off = off_text(V, F)
_obj = obj_text(V, F)
_ply = ply_text(V, F)
_plyb = ply_binary(V, F)
_stlb = stl_binary(V, F)
_stl = stl_text(V, F)


def _trimesh_exports():
    """PLY, STL and GLB as trimesh writes them (other writers than the conftest ones)."""
    import trimesh

    m = trimesh.Trimesh(V, F, process=False)
    return m.export(file_type="ply"), m.export(file_type="stl"), m.export(file_type="glb")


_plyt, _stlt, _glb = _trimesh_exports()


def _binary_ply_head(nv):
    return ("ply\nformat binary_little_endian 1.0\nelement vertex %d\nproperty float x\nproperty float y\n"
            "property float z\nend_header\n" % nv).encode()


# name: (file name, content; None = missing, "DIR" = a directory, or a str/bytes body)
CASES = {
    "missing": ("missing.off", None),
    "directory": ("folder.off", "DIR"),
    "empty": ("empty.obj", b""),
    "blank": ("blank.off", b"  \n\t\r\n"),
    "comments_only": ("comments.off", "# one\n# two\n"),
    "garbage_binary_off": ("garbage.off", bytes(range(256)) * 4),
    "garbage_text_obj": ("garbage.obj", "hello\nworld\n"),
    "garbage_text_not_utf8": ("garbage8.obj", b"hello world\nthis is not a mesh \xff\xfe\n"),
    "garbage_glb": ("garbage.glb", b"glTF" + bytes(range(200))),
    "truncated_glb": ("trunc.glb", _glb[: len(_glb) // 2]),
    "gltf_without_meshes": ("empty.gltf", '{"asset": {"version": "2.0"}}'),
    "gltf_not_json": ("text.gltf", "this is not json\n"),
    "garbage_ply": ("garbage.ply", b"\x89PNG" + bytes(range(200))),
    "garbage_stl": ("garbage.stl", b"\x01\x02" * 100),
    "binary_off": ("bin.off", b"OFF BINARY\n" + bytes(40)),
    "four_d_off": ("4d.off", "4OFF\n3 1 0\n0 0 0 0\n1 0 0 0\n0 1 0 0\n3 0 1 2\n"),
    "truncated_off": ("trunc.off", _off[: len(_off) // 2]),
    "truncated_obj_line": ("trunc.obj", _obj[: _obj.index("\n", 100)] + "\nv 0.5 0.5\n"),
    "truncated_ply": ("trunc.ply", _ply[: len(_ply) * 2 // 3]),
    "truncated_binary_ply": ("truncb.ply", _plyb[: len(_plyb) - 7]),
    "truncated_stl": ("trunc.stl", _stl[: len(_stl) // 2]),
    "truncated_binary_stl": ("truncb.stl", _stlb[: len(_stlb) - 20]),
    "off_longer_than_header": ("long.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n3 0 2 1\n"),
    "ply_longer_than_header": ("long.ply", PLY_HEAD + "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n3 0 2 1\n"),
    "absurd_off": ("absurd.off", "OFF\n1000000000000 1000000000000 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"),
    "absurd_ply": ("absurd.ply", PLY_HEAD.replace("vertex 3", "vertex 999999999999") + "0 0 0\n"),
    "absurd_binary_ply": ("absurdb.ply", _binary_ply_head(10 ** 12) + bytes(24)),
    "absurd_binary_stl": ("absurd.stl", bytes(80) + np.uint32(4000000000).tobytes() + bytes(100)),
    "nan_off": ("nan.off", "OFF\n3 1 0\n0 0 0\nnan 1 0\n0 1 0\n3 0 1 2\n"),
    "inf_obj": ("inf.obj", "v 0 0 0\nv 1 0 inf\nv 0 1 0\nf 1 2 3\n"),
    "nan_binary_ply": ("nanb.ply", ply_binary(np.where(V == V[5, 0], np.nan, V), F)),
    "huge_coordinates": ("huge.off", off_text(TRI * 1e300, [[0, 1, 2]])),
    "face_out_of_range": ("oor.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n"),
    "face_negative": ("neg.ply", PLY_HEAD + "0 0 0\n1 0 0\n0 1 0\n3 0 -1 2\n"),
    "face_zero_obj": ("zero.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n"),
    "face_beyond_int64": ("big.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99999999999999999999999\n"),
    "face_not_integer": ("float.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 1.5\n"),
    "face_two_vertices": ("two.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n"),
    "all_degenerate": ("degen.off", "OFF\n4 2 0\n0 0 0\n1 0 0\n2 0 0\n3 0 0\n3 0 1 2\n3 1 2 3\n"),
    "all_repeated_index": ("rep.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 1 2\nf 2 3 3\n"),
    "fewer_vertices_than_k": ("tetra.off", off_text(np.eye(4, 3), [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])),
    "point_cloud_too_small": ("pc.ply", ply_text(V[:10])),
    "collinear_point_cloud": ("line.off", off_text(np.outer(np.arange(30), [1.0, 2.0, 3.0]))),
    "coincident_points": ("same.obj", "v 1 1 1\n" * 30),
    "ply_without_z": ("noz.ply", PLY_HEAD.replace("property float z\n", "") + "0 0\n1 0\n0 1\n3 0 1 2\n"),
    "ply_unknown_format": ("fmt.ply", PLY_HEAD.replace("ascii", "utf16")),
    "ply_unknown_type": ("type.ply", PLY_HEAD.replace("float x", "quad x")),
    "ply_no_vertex_indices": ("nofaces.ply", PLY_HEAD.replace("vertex_indices", "colours")
                              + "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"),
    "unsupported_extension": ("mesh.xyz", "0 0 0\n"),
}


def make_case(folder, spec):
    """Write a case (file name, content) into folder: None = leave it missing, "DIR" = a folder,
    str or bytes = the file's content. Returns the path."""
    name, content = spec
    path = os.path.join(folder, name)
    if content == "DIR":
        os.makedirs(path, exist_ok=True)
    elif content is not None:
        with open(path, "wb") as fh:
            fh.write(content if isinstance(content, bytes) else content.encode())
    return path


def leftovers(folder):
    """Temporary files of atomic writes left in a folder (recursively)."""
    return [os.path.join(r, f) for r, _, fs in os.walk(folder) for f in fs if f.startswith(".tmp-")]


def assert_one_line_error(code, err, name, want=3):
    assert code == want, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fmatch: error: "), err
    assert "internal error" not in lines[0] and name in lines[0], err


# cases about too few vertices for k: eval and transfer build no eigenbasis, so such meshes are valid there
FEW_VERTICES = {"fewer_vertices_than_k", "point_cloud_too_small"}


@pytest.mark.parametrize("command", ["preprocess", "match", "eval", "transfer", "train"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_mesh_through_every_command(env, tmp_path, command, case):
    if case in FEW_VERTICES and command in ("eval", "transfer"):
        pytest.skip("eval and transfer use no eigenbasis")
    if command == "train" and case in ("missing", "unsupported_extension"):
        pytest.skip("train lists a folder: such files are not part of it")  # a missing folder: test_robustness
    d = str(tmp_path)
    bad = make_case(d, CASES[case])
    out = os.path.join(d, "out")
    name = os.path.basename(bad)
    if command == "preprocess":
        code, _, err = run_cli("preprocess", bad, "--k", 20, "--no-cache", "-q")
    elif command == "match":
        code, _, err = run_cli("match", bad, env["b"], "-o", out + ".txt", "--model", env["model"], "--tta", 0,
                               "--cache-dir", env["cache"], "-q")
    elif command == "eval":
        code, _, err = run_cli("eval", bad, env["b"], env["map"], "--gt", "identity", "--csv", out + ".csv", "-q")
    elif command == "transfer":
        code, _, err = run_cli("transfer", bad, env["b"], env["map"], "--out-dir", out, "-q")
    else:
        data = os.path.join(d, "data")
        os.makedirs(data, exist_ok=True)
        for f in env["files"][:2]:
            shutil.copy(f, data)
        bad = make_case(data, CASES[case])
        code, _, err = run_cli("train", "--data", data, "--steps", 2, "--k", 30, "--sample", 50,
                               "--out", out + ".pt", "--cache-dir", env["cache"], "-q")
    assert_one_line_error(code, err, name)
    assert not [p for p in os.listdir(d) if p.startswith("out")], os.listdir(d)
    assert not leftovers(d)


@pytest.mark.parametrize("case", sorted(set(CASES) - {"unsupported_extension", "missing", "directory"}))
def test_bad_mesh_is_an_input_error_from_load_mesh(case, tmp_path):
    path = make_case(str(tmp_path), CASES[case])
    try:
        m = load_mesh(path, min_vertices=21)
    except InputError as exc:
        assert "\n" not in str(exc) and os.path.basename(path) in str(exc)
    else:  # only a point cloud too small for k can load, with min_vertices
        pytest.fail(f"loaded {m.n_vertices} vertices")


def test_unreadable_mesh_file(tmp_path, monkeypatch):
    """A file that exists but cannot be read (permission denied; root reads everything, so the
    open is made to fail): one line, exit 3, whatever user runs the tests."""
    import builtins

    path = str(tmp_path / "locked.off")
    with open(path, "w") as fh:
        fh.write(off_text(V, F))
    real_open = builtins.open

    def deny(file, *a, **kw):
        if os.fspath(file) == path:
            raise PermissionError(13, "Permission denied", path)
        return real_open(file, *a, **kw)

    monkeypatch.setattr(builtins, "open", deny)
    code, _, err = run_cli("preprocess", path, "--k", 20, "--no-cache", "-q")
    assert_one_line_error(code, err, "locked.off")
    assert "permission denied" in err


def test_bad_mesh_through_a_real_process(tmp_path):
    path = make_case(str(tmp_path), CASES["absurd_binary_ply"])
    p = subprocess.run([sys.executable, "-m", "fmatch_cli.cli", "preprocess", path, "--no-cache"],
                       capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, OPENBLAS_NUM_THREADS="1"))
    assert_one_line_error(p.returncode, p.stderr, "absurdb.ply")
    assert "truncated" in p.stderr


def test_all_bad_files_together_exit_3_and_mixed_exit_5(tmp_path, sphere):
    bad = [make_case(str(tmp_path), CASES[c]) for c in ("nan_off", "truncated_ply")]
    code, _, err = run_cli("preprocess", *bad, "--k", 20, "--no-cache")
    assert code == 3 and len(err.strip().splitlines()) == 2 and "Traceback" not in err
    from conftest import write_mesh

    good = write_mesh(tmp_path / "good.off", *sphere)
    code, out, err = run_cli("preprocess", good, *bad, "--k", 20, "--no-cache")
    assert code == 5 and len(err.strip().splitlines()) == 2 and "computed" in out


# ----------------------------------------------------------------------------- properties

PROPS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
VALID = {".off": _off.encode(), ".obj": _obj.encode(), ".ply": _ply.encode(), "b.ply": _plyb,
         ".stl": _stl.encode(), "b.stl": _stlb, "t.ply": _plyt, "t.stl": _stlt, ".glb": _glb}


def _check(tmp_path, ext, data):
    path = str(tmp_path / ("x" + ext[-4:]))
    with open(path, "wb") as fh:
        fh.write(data)
    try:
        m = load_mesh(path)
    except InputError as exc:
        assert "\n" not in str(exc) and "x." in str(exc)
        return
    assert m.vertices.shape[1] == 3 and np.isfinite(m.vertices).all()
    assert len(m.faces) == 0 or (m.faces.min() >= 0 and m.faces.max() < m.n_vertices)
    assert m.to_cleaned.shape == (m.n_original,) and m.to_cleaned.max() < m.n_vertices


@PROPS
@given(ext=st.sampled_from([".off", ".obj", ".ply", ".stl", ".glb"]), data=st.binary(max_size=2000))
def test_random_bytes_only_raise_input_error(tmp_path, ext, data):
    _check(tmp_path, ext, data)


@PROPS
@given(ext=st.sampled_from([".ply", ".stl", ".off"]), data=st.binary(max_size=600))
def test_random_bytes_after_a_valid_header_only_raise_input_error(tmp_path, ext, data):
    head = {".ply": PLY_HEAD.encode(), ".stl": b"solid x\nfacet normal 0 0 1\nouter loop\nvertex ",
            ".off": b"OFF\n3 1 0\n"}[ext]
    _check(tmp_path, ext, head + data)


@PROPS
@given(ext=st.sampled_from(sorted(VALID)), frac=st.floats(0, 1, exclude_max=True))
def test_truncated_valid_files_only_raise_input_error(tmp_path, ext, frac):
    data = VALID[ext]
    _check(tmp_path, ext, data[: int(frac * len(data))])


@PROPS
@given(ext=st.sampled_from(sorted(VALID)), edits=st.lists(
    st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 255)), min_size=1, max_size=6))
def test_corrupted_valid_files_only_raise_input_error(tmp_path, ext, edits):
    data = bytearray(VALID[ext])
    for pos, byte in edits:
        data[int(pos * len(data))] = byte
    _check(tmp_path, ext, bytes(data))


OFF_ALPHABET = "OFF0123456789  \n\n.-+eEnaif#x\r\t"


@PROPS
@given(ext=st.sampled_from([".off", ".obj"]), body=st.text(OFF_ALPHABET + "vf/", max_size=400))
def test_text_mesh_readers_on_mesh_like_text(tmp_path, ext, body):
    _check(tmp_path, ext, (("OFF\n" if ext == ".off" else "") + body).encode())
