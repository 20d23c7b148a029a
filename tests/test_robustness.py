"""Robustness: every bad input through every subcommand that reads meshes, maps or checkpoints.

For each bad input: the documented exit code, one line `fmatch: error: ...` naming the file,
no traceback, and no output (nor temporary file) left behind. Property tests feed the readers
random bytes and truncated / corrupted valid files. Interrupting `fmatch train` leaves a valid
checkpoint; interrupting a batch leaves only complete outputs; concurrent `fmatch preprocess`
runs on one mesh share one valid cache entry.

The exit-code matrix runs the CLI in-process (`fmatch_cli.cli.main`, the console script's entry
point: the same code path as the `fmatch` executable, without paying the torch import for each
of ~150 cases); the signal and concurrency tests use real processes.
"""
import io
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import warnings

import numpy as np
import pytest
import torch

torch.set_num_threads(1)  # more threads than free cores spin-wait
import trimesh  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from fmatch_cli import cli  # noqa: E402
from fmatch_cli.spectral.cache import SpectralCache  # noqa: E402
from fmatch_cli.nn.checkpoint import load_model, read_checkpoint  # noqa: E402
from fmatch_cli.errors import CheckpointError, InputError  # noqa: E402
from fmatch_cli.io.map_files import read_baryc_gt, read_map, read_vertex_list  # noqa: E402
from fmatch_cli.io.mesh import load_mesh  # noqa: E402
from fmatch_cli.train.trainer import Trainer, TrainConfig  # noqa: E402

from conftest import run_cli  # noqa: E402
from test_bad_input import leftovers, make_case  # noqa: E402

N = 642  # vertices of the test spheres (icosphere, 3 subdivisions)
PROPS = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


# ----------------------------------------------------------------------------- helpers


fm = run_cli  # the in-process CLI runner of conftest.py: (exit code, stdout, stderr)


def _default_sigint():
    """In the child: Ctrl-C's default action, as in a terminal. A shell script's background job
    (`pytest &`) starts with SIGINT ignored, which the child would inherit."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def fm_proc(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "fmatch_cli.cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint, **kw)


def assert_one_line_error(res, code, name=None):
    rc, _, err = res
    assert rc == code, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fmatch: error: "), err
    assert "internal error" not in lines[0], err
    if name:
        assert name in lines[0], err


def off_text(v, f):
    return "OFF\n%d %d 0\n" % (len(v), len(f)) + "".join("%.17g %.17g %.17g\n" % tuple(x) for x in v) + \
        "".join("3 %d %d %d\n" % tuple(x) for x in f)


SMALL_SPHERE = trimesh.creation.icosphere(subdivisions=1)  # 42 vertices: for the property tests
V, F = np.asarray(SMALL_SPHERE.vertices), np.asarray(SMALL_SPHERE.faces)


# ----------------------------------------------------------------------------- bad meshes: test_bad_input.py


def test_train_on_a_missing_or_empty_folder(env, tmp_path):
    assert_one_line_error(fm("train", "--data", tmp_path / "nope", "--out", tmp_path / "m.pt", "-q"), 3, "nope")
    assert_one_line_error(fm("train", "--data", tmp_path, "--out", tmp_path / "m.pt", "-q"), 3, "at least 2")
    assert not os.path.exists(tmp_path / "m.pt")


def test_k_larger_than_the_mesh(env, tmp_path):
    """--k beyond the vertex count: a clear error from preprocess and train (match takes k from the model)."""
    assert_one_line_error(fm("preprocess", env["a"], "--k", 2000, "--no-cache", "-q"), 3, "s0.obj")
    res = fm("train", "--data", os.path.dirname(env["a"]), "--k", 2000, "--steps", 1, "--out", tmp_path / "m.pt",
             "--no-cache", "-q")
    assert_one_line_error(res, 3, "at least 2001")
    assert not os.listdir(tmp_path)


# ----------------------------------------------------------------------------- bad maps


def _npy(arr, allow_pickle=False):
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=allow_pickle)
    return buf.getvalue()


def _text(values):
    return "".join(f"{v}\n" for v in values).encode()


_good_npy = _npy(np.arange(N, dtype=np.int64))


def _absurd_npy():
    """A valid .npy header announcing 10^13 int64 entries, followed by 24 bytes."""
    hdr = "{'descr': '<i8', 'fortran_order': False, 'shape': (10000000000000,), }"
    hdr = hdr + " " * (117 - len(hdr)) + "\n"
    return b"\x93NUMPY\x01\x00" + len(hdr).to_bytes(2, "little") + hdr.encode() + b"\0" * 24


MAP_CASES = {
    "missing": ("missing.txt", None),
    "directory": ("folder.txt", "DIR"),
    "empty": ("empty.txt", b""),
    "garbage_binary": ("garbage.txt", bytes(range(256)) * 4),
    "wrong_length_short": ("short.txt", _text(range(N - 1))),
    "wrong_length_long": ("long.txt", _text(range(N + 1))),
    "two_columns": ("twocol.txt", b"".join(b"%d %d\n" % (i, i) for i in range(N))),
    "non_integer": ("float.txt", _text(list(range(N - 1)) + [1.5])),
    "not_a_number": ("word.txt", _text(list(range(N - 1)) + ["abc"])),
    "out_of_range": ("oor.txt", _text(list(range(N - 1)) + [N])),
    "negative": ("negative.txt", _text([-1] + list(range(1, N)))),
    "nan": ("nan.txt", _text(list(range(N - 1)) + ["nan"])),
    "inf": ("inf.txt", _text(list(range(N - 1)) + ["inf"])),
    "huge": ("huge.txt", _text(list(range(N - 1)) + ["1e30"])),
    "pickled_npy": ("pickled.npy", _npy(np.array([{"a": 1}] * N, dtype=object), allow_pickle=True)),
    "npy_with_nan": ("nan.npy", _npy(np.r_[np.arange(N - 1.0), np.nan])),
    "npy_2d": ("twod.npy", _npy(np.zeros((3, N), np.int64))),
    "npy_bool": ("bool.npy", _npy(np.ones(N, bool))),
    "npy_truncated": ("truncated.npy", _good_npy[: len(_good_npy) // 2]),
    "npy_absurd_header": ("absurd.npy", _absurd_npy()),
    "npy_not_numpy": ("text.npy", _text(range(N))),
    "unsupported_extension": ("map.csv", _text(range(N))),
}


@pytest.mark.parametrize("command", ["eval", "transfer"])
@pytest.mark.parametrize("case", sorted(MAP_CASES))
def test_bad_map_through_eval_and_transfer(env, tmp_path, command, case):
    d = str(tmp_path)
    bad = make_case(d, MAP_CASES[case])
    out = os.path.join(d, "out")
    if command == "eval":
        res = fm("eval", env["a"], env["b"], bad, "--gt", "identity", "--csv", out + ".csv",
                 "--plot", out + ".png", "-q")
    else:
        res = fm("transfer", env["a"], env["b"], bad, "--out-dir", out, "--png", "-q")
    assert_one_line_error(res, 3, os.path.basename(bad))
    assert not [p for p in os.listdir(d) if p.startswith("out")], os.listdir(d)
    assert not leftovers(d)


def test_good_map_passes_eval_and_transfer(env, tmp_path):
    """The control for the matrix above: the same commands succeed on a valid map."""
    rc, _, err = fm("eval", env["a"], env["b"], env["map"], "--gt", "identity", "--csv", tmp_path / "r.csv", "-q")
    assert rc == 0, err
    rc, out, err = fm("transfer", env["a"], env["b"], env["map"], "--out-dir", tmp_path / "t", "-q")
    assert rc == 0, err
    assert sorted(os.listdir(tmp_path / "t")) == ["a_s0.ply", "b_s1.ply"]


def test_bad_prediction_in_dataset_eval(env, tmp_path):
    """Dataset mode: one bad prediction among good ones is reported on one line, exit 5."""
    data = tmp_path / "data"
    os.makedirs(data / "off")
    os.makedirs(data / "corres")
    for f in env["files"]:
        m = load_mesh(f)
        stem = os.path.splitext(os.path.basename(f))[0]
        (data / "off" / f"{stem}.off").write_text(off_text(m.vertices, m.faces))
        (data / "corres" / f"{stem}.vts").write_text("".join(f"{i + 1}\n" for i in range(N)))
    (tmp_path / "pairs.txt").write_text("s0 s1\ns1 s2\n")
    pred = tmp_path / "pred"
    os.makedirs(pred)
    shutil.copy(env["map"], pred / "s0__s1.txt")
    (pred / "s1__s2.txt").write_text("".join(f"{i}\n" for i in range(N - 1)))  # one entry short
    res = fm("eval", "--data", data, "--pairs", tmp_path / "pairs.txt", "--pred-dir", pred, "-q")
    assert_one_line_error(res, 5, "s1__s2.txt")


# ----------------------------------------------------------------------------- bad checkpoints


def _ck(env):
    return torch.load(env["model"], weights_only=True)


CHECKPOINT_CASES = {
    "missing": lambda p, env: None,
    "directory": lambda p, env: os.makedirs(p),
    "text": lambda p, env: open(p, "w").write("this is not a checkpoint\n"),
    "empty": lambda p, env: open(p, "w").close(),
    "truncated": lambda p, env: open(p, "wb").write(open(env["model"], "rb").read()[:5000]),
    "torch_foreign_dict": lambda p, env: torch.save({"weights": torch.zeros(3)}, p),
    "torch_tensor": lambda p, env: torch.save(torch.zeros(3), p),
    "format_99": lambda p, env: torch.save({**_ck(env), "fmatch_checkpoint": 99}, p),
    "format_not_an_int": lambda p, env: torch.save({**_ck(env), "fmatch_checkpoint": torch.ones(2)}, p),
    "corrupt_config": lambda p, env: torch.save({**_ck(env), "config_json": "{not json"}, p),
    "config_without_k": lambda p, env: torch.save({**_ck(env), "config_json": '{"model": {}}'}, p),
    "weights_do_not_fit": lambda p, env: torch.save({**_ck(env), "model": {"x": torch.zeros(1)}}, p),
}


@pytest.mark.parametrize("case", sorted(CHECKPOINT_CASES))
def test_bad_checkpoint_through_match(env, tmp_path, case):
    ck = str(tmp_path / "model.pt")
    CHECKPOINT_CASES[case](ck, env)
    out = tmp_path / "corr.txt"
    res = fm("match", env["a"], env["b"], "-o", out, "--model", ck, "--tta", 0, "--cache-dir", env["cache"], "-q")
    assert_one_line_error(res, 4, "model.pt")
    assert not os.path.exists(out) and not leftovers(tmp_path)


def test_bad_checkpoint_through_batch_match(env, tmp_path):
    (tmp_path / "pairs.txt").write_text(f"{env['a']} {env['b']}\n")
    (tmp_path / "model.pt").write_text("junk")
    res = fm("match", "--pairs", tmp_path / "pairs.txt", "--out-dir", tmp_path / "maps", "--model",
             tmp_path / "model.pt", "--cache-dir", env["cache"], "-q")
    assert_one_line_error(res, 4, "model.pt")
    assert not os.path.exists(tmp_path / "maps") or not os.listdir(tmp_path / "maps")


RESUME_CASES = sorted(set(CHECKPOINT_CASES) - {"missing"}) + ["no_train_state", "other_model_options",
                                                             "damaged_train_state"]


@pytest.mark.parametrize("case", RESUME_CASES)
def test_bad_checkpoint_through_train_resume(env, tmp_path, case):
    ck = str(tmp_path / "model.pt")
    if case == "no_train_state":
        torch.save({k: v for k, v in _ck(env).items() if k != "train_state"}, ck)
    elif case == "other_model_options":
        shutil.copy(env["model"], ck)  # trained with a smaller width than the CLI's model
    elif case == "damaged_train_state":
        torch.save({**_ck(env), "train_state": {"step": 1}}, ck)
    else:
        CHECKPOINT_CASES[case](ck, env)
    before = open(ck, "rb").read() if os.path.isfile(ck) else None
    res = fm("train", "--data", os.path.dirname(env["a"]), "--resume", "--out", ck, "--steps", 5, "--k", 30,
             "--sample", 50, "--cache-dir", env["cache"], "-q")
    assert_one_line_error(res, 4 if case != "directory" else res[0], "model.pt")  # a folder: 3 (bad --out) or 4
    assert res[0] in (3, 4)
    if before is not None:
        assert open(ck, "rb").read() == before  # the checkpoint is not overwritten
    assert not leftovers(tmp_path)


# ----------------------------------------------------------------------------- bad output locations


def test_outputs_in_impossible_locations(env, tmp_path, monkeypatch):
    """An output under a regular file (or that is a folder): exit 3 before any work, nothing written."""
    under = os.path.join(env["afile"], "sub", "x")
    m = ("--model", env["model"], "--tta", 0, "--cache-dir", env["cache"], "-q")
    ok = tmp_path / "ok.txt"
    cases = [
        ("match", env["a"], env["b"], "-o", under + ".txt", *m),
        ("match", env["a"], env["b"], "-o", ok, "--fmap", under + ".npy", *m),
        ("match", env["a"], env["b"], "-o", ok, "--write-ba", *m),  # ok_ba.txt is a folder, made below
        ("eval", env["a"], env["b"], env["map"], "--gt", "identity", "--csv", under + ".csv", "-q"),
        ("eval", env["a"], env["b"], env["map"], "--gt", "identity", "--plot", under + ".png", "-q"),
        ("transfer", env["a"], env["b"], env["map"], "--out-dir", under, "-q"),
        ("train", "--data", os.path.dirname(env["a"]), "--out", under + ".pt", "--steps", 100000, "--k", 30,
         "--cache-dir", env["cache"], "-q"),
        ("train", "--data", os.path.dirname(env["a"]), "--out", tmp_path, "--steps", 100000, "--k", 30,
         "--cache-dir", env["cache"], "-q"),
    ]
    os.makedirs(tmp_path / "ok_ba.txt")
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(f"{env['a']} {env['b']}\n")
    cases.append(("match", "--pairs", pairs, "--out-dir", under, *m))
    def no_work(*a, **kw):  # the check comes before any work: reaching it is a failure (exit 1)
        raise AssertionError("the work started before the output was checked")

    import fmatch_cli.evaluate
    import fmatch_cli.matching.pipeline
    import fmatch_cli.train.trainer
    import fmatch_cli.outputs.transfer

    for target in (fmatch_cli.matching.pipeline.Matcher, fmatch_cli.train.trainer.Trainer):
        monkeypatch.setattr(target, "__init__", no_work)
    monkeypatch.setattr(fmatch_cli.evaluate, "load_ground_truth", no_work)
    monkeypatch.setattr(fmatch_cli.outputs.transfer, "transfer", no_work)
    for args in cases:
        res = fm(*args)
        assert_one_line_error(res, 3)
        assert "cannot write" in res[2], (args, res[2])
    assert not os.path.exists(ok)
    assert sorted(os.listdir(tmp_path)) == ["ok_ba.txt", "pairs.txt"]
    assert not leftovers(tmp_path)


def test_output_in_a_new_folder_is_created(env, tmp_path):
    out = tmp_path / "new" / "deeper" / "corr.txt"
    rc, _, err = fm("match", env["a"], env["b"], "-o", out, "--model", env["model"], "--tta", 0,
                    "--cache-dir", env["cache"], "-q")
    assert rc == 0, err
    read_map(out, n_source=N, n_target=N)


def test_unwritable_cache_is_only_a_warning(env, tmp_path):
    rc, _, err = fm("preprocess", env["a"], "--k", 30, "--cache-dir", os.path.join(env["afile"], "cache"))
    assert rc == 0, err
    assert "fmatch: warning: cannot write cache entry" in err and "Traceback" not in err


def test_read_only_folder(env, tmp_path, monkeypatch):
    """An output in a read-only folder: exit 3 before any work. Root may write anywhere, so there
    the permission check is made to answer as it does for other users (os.access denies)."""
    ro = tmp_path / "ro"
    os.makedirs(ro)
    os.chmod(ro, 0o555)
    if os.geteuid() == 0:
        import fmatch_cli.io.map_files as io_maps

        real = os.access
        monkeypatch.setattr(io_maps.os, "access",
                            lambda p, mode, **kw: False if os.path.abspath(p) == str(ro) else real(p, mode, **kw))
    try:
        res = fm("match", env["a"], env["b"], "-o", ro / "x.txt", "--model", env["model"], "--tta", 0,
                 "--cache-dir", env["cache"], "-q")
        assert_one_line_error(res, 3, "not writable")
        assert os.listdir(ro) == []
    finally:
        os.chmod(ro, 0o755)


# ----------------------------------------------------------------------------- property tests


VALID_MAP = {".txt": _text(range(len(V))), ".npy": _npy(np.arange(len(V), dtype=np.int64))}
_PROP_DIR = tempfile.mkdtemp(prefix="fmatch-props-")


def _write(ext, data):
    path = os.path.join(_PROP_DIR, "x" + ext)
    with open(path, "wb") as fh:
        fh.write(data)
    return path


def _read_map_or_input_error(path, n):
    try:
        arr = read_map(path, n_source=n, n_target=n)
    except InputError as exc:
        assert "\n" not in str(exc)
        return
    assert arr.dtype == np.int64 and arr.shape == (n,) and arr.min() >= 0 and arr.max() < n


@PROPS
@given(ext=st.sampled_from([".txt", ".npy"]), data=st.binary(max_size=1000), prefix=st.booleans())
def test_map_reader_on_random_bytes(ext, data, prefix):
    if ext == ".npy" and prefix:
        data = b"\x93NUMPY\x01\x00" + data  # get past the magic check
    _read_map_or_input_error(_write(ext, data), len(V))


@PROPS
@given(ext=st.sampled_from([".txt", ".npy"]), frac=st.floats(0, 1),
       edits=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 255)), max_size=3))
def test_map_reader_on_truncated_and_corrupted_files(ext, frac, edits):
    data = bytearray(VALID_MAP[ext])
    for pos, byte in edits:
        data[int(pos * len(data))] = byte
    _read_map_or_input_error(_write(ext, bytes(data[: int(frac * len(data))])), len(V))


@PROPS
@given(ext=st.sampled_from([".vts", ".txt", ".npy", ".baryc_gt"]), data=st.binary(max_size=600))
def test_ground_truth_readers_on_random_bytes(ext, data):
    path = _write(ext, data)
    try:
        if ext == ".baryc_gt":
            face, weights = read_baryc_gt(path, n_faces_full=len(F))
        else:
            idx = read_vertex_list(path, n_vertices=len(V))
    except InputError as exc:
        assert "\n" not in str(exc)
        return
    if ext == ".baryc_gt":  # what was read is usable: faces in range, finite weights, one row each
        assert face.dtype.kind == "i" and weights.shape == (len(face), 3) and np.isfinite(weights).all()
        assert len(face) == 0 or (face.min() >= 0 and face.max() < len(F))
    else:
        assert idx.dtype == np.int64 and idx.ndim == 1 and (len(idx) == 0 or (idx.min() >= 0 and idx.max() < len(V)))


@pytest.fixture(scope="module")
def checkpoint_bytes(env):
    with open(env["model"], "rb") as fh:
        return fh.read()


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frac=st.floats(0, 1), edits=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 255)),
                                             max_size=4), junk=st.binary(max_size=200), use_junk=st.booleans())
def test_checkpoint_reader_on_random_truncated_and_corrupted_files(checkpoint_bytes, frac, edits, junk, use_junk):
    data = bytearray(checkpoint_bytes)
    for pos, byte in edits:
        data[int(pos * len(data))] = byte
    data = junk if use_junk else bytes(data[: int(frac * len(data))])
    path = _write(".pt", data)
    try:
        model, cfg = load_model(path)
    except CheckpointError as exc:
        assert "\n" not in str(exc)
        return
    # a file that still loads (an edit in padding or inside a weight) gives the whole model
    original = torch.load(io.BytesIO(checkpoint_bytes), weights_only=True)["model"]
    state = model.state_dict()
    assert set(state) == set(original)
    assert all(state[k].shape == original[k].shape for k in original)
    assert int(cfg["k"]) == 30


# ----------------------------------------------------------------------------- interruption and concurrency


def _wait_for(cond, proc, timeout):
    t0 = time.perf_counter()
    while not cond():
        if proc.poll() is not None:
            pytest.fail(f"process ended early (rc {proc.returncode}): {proc.communicate()[1][-2000:]}")
        if time.perf_counter() - t0 > timeout:
            proc.kill()
            pytest.fail("timed out")
        time.sleep(0.05)


def _interrupt_when(ready, proc, timeout=90):
    """SIGINT `proc` once `ready()` holds; check it exits 130 with one clean line; its stderr."""
    try:
        _wait_for(ready, proc, timeout)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "fmatch: interrupted"
    return err


def test_sigint_during_training_leaves_a_valid_checkpoint(env, tmp_path):
    out = tmp_path / "model.pt"
    data = os.path.dirname(env["a"])
    p = fm_proc("train", "--data", data, "--steps", 100000, "--out", out, "--checkpoint-every", 1, "--k", 30,
                "--sample", 100, "--cache-dir", env["cache"], "-q")
    err = _interrupt_when(lambda: os.path.exists(out), p)
    assert not leftovers(tmp_path)
    obj = read_checkpoint(str(out))
    st_ = obj["train_state"]
    assert st_["step"] >= 1 and obj["config"]["train"]["steps"] == st_["step"]
    # it resumes: one more step from where it stopped
    cfg = TrainConfig(steps=st_["step"] + 1, k=30, sample=100, checkpoint_every=1e9)
    tr = Trainer(env["files"], cfg, str(out), cache_dir=env["cache"], resume=True, log=lambda *a: None)
    assert tr.step == st_["step"]
    tr.run()
    assert read_checkpoint(str(out))["train_state"]["step"] == st_["step"] + 1


def test_sigint_during_batch_matching_leaves_only_complete_outputs(env, tmp_path):
    names = env["files"]
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for a in names for b in names if a != b))  # 6 pairs
    maps = tmp_path / "maps"
    m = ("--model", env["model"], "--cache-dir", env["cache"], "-q")
    p = fm_proc("match", "--pairs", pairs, "--out-dir", maps, "--tta", 10, *m)
    err = _interrupt_when(lambda: os.path.isdir(maps) and any(f.endswith(".txt") for f in os.listdir(maps)), p)
    assert not leftovers(tmp_path)
    done = sorted(os.listdir(maps))
    assert 1 <= len(done) < 6, done
    for f in done:
        assert f.endswith(".txt") and not f.startswith(".")
        with open(maps / f) as fh:
            assert len(fh.read().splitlines()) == N
        read_map(maps / f, n_source=N, n_target=N)
    # a re-run matches only the rest
    rc, _, err = fm("match", "--pairs", pairs, "--out-dir", maps, "--tta", 0, *m)
    assert rc == 0, err
    assert len(os.listdir(maps)) == 6 and not leftovers(tmp_path)


def test_ctrl_c_during_parallel_batch_matching(env, tmp_path):
    """--jobs 2 and SIGINT to the whole process group (as Ctrl-C sends it): the pairs not started
    are dropped, those in flight finish, every output is complete, no worker prints a traceback."""
    shapes = tmp_path / "shapes"
    os.makedirs(shapes)
    names = []
    for i in range(5):
        names.append(str(shapes / f"p{i}.obj"))
        shutil.copy(env["files"][i % 3], names[-1])
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for a in names for b in names if a != b))  # 20 pairs
    maps = tmp_path / "maps"
    p = fm_proc("match", "--pairs", pairs, "--out-dir", maps, "--tta", 10, "--jobs", 2, "--model", env["model"],
                "--cache-dir", env["cache"], "-q", start_new_session=True)
    try:
        _wait_for(lambda: os.path.isdir(maps) and any(f.endswith(".txt") for f in os.listdir(maps)), p, 90)
        os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines() == ["fmatch: interrupted"], err
    assert not leftovers(tmp_path)
    done = os.listdir(maps)
    assert 1 <= len(done) < 20, done
    for f in done:
        read_map(maps / f, n_source=N, n_target=N)


def test_concurrent_preprocess_of_one_mesh(env, tmp_path):
    cache = tmp_path / "cache"
    procs = [fm_proc("preprocess", env["a"], "--k", 20, "--cache-dir", cache, "-q") for _ in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
        assert "Traceback" not in err
    entries = os.listdir(cache)
    assert len(entries) == 1 and entries[0].endswith(".npz"), entries
    c = SpectralCache(str(cache))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a corrupt entry would warn
        s = c.load(str(cache / entries[0]), 20)
    assert s is not None and s.k == 20 and s.n_vertices == N
