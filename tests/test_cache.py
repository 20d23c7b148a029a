"""Spectral cache: hits, misses, k changes, corruption, concurrent writers."""
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

from conftest import write_mesh
from fmatch_cli.spectral import cache as cache_mod
from fmatch_cli.spectral.cache import SpectralCache, default_cache_dir, mesh_key, save_npz_atomic
from fmatch_cli.io.mesh import load_mesh
from fmatch_cli.spectral.basis import compute_spectral

K = 20


@pytest.fixture
def mesh(sphere):
    from fmatch_cli.io.mesh import validate

    v, f = sphere
    return validate("sphere.off", v * [1.0, 1.2, 0.9], f)  # no exact multiplicities


def _entries(folder):
    return sorted(os.listdir(folder))


def _same(a, b):
    for name in ("vertices", "faces", "mass", "evals", "evecs", "wks", "centre"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    for name in ("grad_x", "grad_y", "stiffness"):
        assert abs(getattr(a, name) - getattr(b, name)).max() == 0, name
    assert a.scale == b.scale


def test_miss_then_hit(tmp_path, mesh):
    c = SpectralCache(str(tmp_path))
    s1 = c.get(mesh, K)
    assert not c.last_hit and _entries(tmp_path) == [mesh_key(mesh) + ".npz"]
    s2 = c.get(mesh, K)
    assert c.last_hit
    _same(s1, s2)
    assert s2.evecs.dtype == np.float32 and s2.k == K
    # a new cache object (a new process) hits too
    c2 = SpectralCache(str(tmp_path))
    c2.get(mesh, K)
    assert c2.last_hit


def test_key_is_content_not_file_name(tmp_path, sphere):
    v, f = sphere
    a = load_mesh(write_mesh(tmp_path / "a.off", v, f))
    b = load_mesh(write_mesh(tmp_path / "b.obj", v, f))
    moved = load_mesh(write_mesh(tmp_path / "c.off", v + 1e-3, f))
    assert mesh_key(a) == mesh_key(b) != mesh_key(moved)
    c = SpectralCache(str(tmp_path / "cache"))
    c.get(a, K)
    c.get(b, K)
    assert c.last_hit
    c.get(moved, K)
    assert not c.last_hit


def test_fewer_eigenpairs_slice_more_recompute(tmp_path, mesh):
    c = SpectralCache(str(tmp_path))
    big = c.get(mesh, 40)
    small = c.get(mesh, 12)
    assert c.last_hit and small.k == 12
    np.testing.assert_array_equal(small.evecs, big.evecs[:, :12])
    # the WKS of a sliced entry is what a fresh k=12 computation gives
    fresh = compute_spectral(mesh, 12)
    np.testing.assert_allclose(small.wks, fresh.wks, atol=1e-4 * np.abs(fresh.wks).max())
    more = c.get(mesh, 60)
    assert not c.last_hit and more.k == 60
    again = c.get(mesh, 50)  # the entry now holds 60
    assert c.last_hit and again.k == 50


def _read(p):
    with open(p, "rb") as fh:
        return fh.read()


def _write(p, data):
    with open(p, "wb") as fh:
        fh.write(data)


def _corrupt_cases():
    def truncate(p):
        data = _read(p)
        _write(p, data[: len(data) // 2])

    def garbage(p):
        _write(p, os.urandom(5000))

    def npy_magic(p):
        np.save(p + ".npy", np.zeros(3))
        os.replace(p + ".npy", p)

    def flip_bytes(p):
        data = bytearray(_read(p))
        mid = len(data) // 2
        data[mid:mid + 64] = bytes(64)
        _write(p, bytes(data))

    def empty(p):
        _write(p, b"")

    def other_version(p):
        with np.load(p) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["format_version"] = np.array(-1)
        save_npz_atomic(p, arrays)

    def missing_array(p):
        with np.load(p) as z:
            arrays = {k: z[k] for k in z.files if k != "evecs"}
        save_npz_atomic(p, arrays)

    def wrong_shape(p):
        with np.load(p) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["evecs"] = arrays["evecs"][:-1]
        save_npz_atomic(p, arrays)

    def sparse_indptr(p):
        with np.load(p) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["grad_x_indptr"] = arrays["grad_x_indptr"][:-2]
        save_npz_atomic(p, arrays)

    def sparse_counts(p):  # the right length, but rows that claim more entries than there are
        with np.load(p) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["stiffness_indptr"] = arrays["stiffness_indptr"] * 2
        save_npz_atomic(p, arrays)

    def sparse_index(p):
        with np.load(p) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["grad_y_indices"] = arrays["grad_y_indices"] + len(arrays["vertices"])
        save_npz_atomic(p, arrays)

    return dict(truncate=truncate, garbage=garbage, npy_magic=npy_magic, flip_bytes=flip_bytes, empty=empty,
                other_version=other_version, missing_array=missing_array, wrong_shape=wrong_shape,
                sparse_indptr=sparse_indptr, sparse_counts=sparse_counts, sparse_index=sparse_index)


CORRUPT = _corrupt_cases()


@pytest.mark.parametrize("case", sorted(CORRUPT))
def test_corrupt_entry_is_detected_warned_once_and_recomputed(tmp_path, mesh, case):
    c = SpectralCache(str(tmp_path))
    good = c.get(mesh, K)
    path = c.path_for(mesh)
    CORRUPT[case](path)
    cache_mod._WARNED.clear()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        s = c.get(mesh, K)
        assert not c.last_hit
        CORRUPT[case](path)  # corrupt again: still one warning for this entry
        c.get(mesh, K)
    msgs = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
    assert len(msgs) == 1 and "corrupt" in msgs[0] and "recomputing" in msgs[0], msgs
    np.testing.assert_allclose(s.evals, good.evals, rtol=1e-5, atol=1e-5)
    c.get(mesh, K)  # the entry was rewritten: a clean hit
    assert c.last_hit
    assert [f for f in os.listdir(tmp_path) if f.startswith(".tmp-")] == []


@pytest.mark.parametrize("case", ["truncate", "wrong_shape", "sparse_indptr", "sparse_counts"])
def test_ensure_hits_misses_and_replaces_corrupt_entries(tmp_path, mesh, case):
    """ensure (fmatch preprocess): False and an entry written on a miss, True on a hit (also for
    fewer eigenpairs), False for more; a corrupt entry is warned about and rewritten."""
    c = SpectralCache(str(tmp_path))
    assert c.ensure(mesh, K) is False and os.path.exists(c.path_for(mesh))
    assert c.ensure(mesh, K) is True and c.ensure(mesh, K - 5) is True
    CORRUPT[case](c.path_for(mesh))
    cache_mod._WARNED.clear()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert c.ensure(mesh, K) is False
    assert any("corrupt" in str(w.message) for w in caught)
    assert c.ensure(mesh, K) is True and c.get(mesh, K).k == K and c.last_hit
    assert c.ensure(mesh, K + 5) is False and c.get(mesh, K + 5).k == K + 5


def test_pickle_is_never_loaded(tmp_path, mesh):
    c = SpectralCache(str(tmp_path))
    c.get(mesh, K)
    path = c.path_for(mesh)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["evals"] = np.array([object()], dtype=object)
    np.savez(path, **arrays)  # an object array is stored as a pickle
    cache_mod._WARNED.clear()
    with pytest.warns(UserWarning, match="corrupt"):
        c.get(mesh, K)
    assert not c.last_hit


def test_save_npz_atomic_leaves_no_temp_files(tmp_path):
    p = str(tmp_path / "sub" / "x.npz")
    save_npz_atomic(p, {"a": np.arange(3)})
    with np.load(p) as z:
        np.testing.assert_array_equal(z["a"], np.arange(3))

    class Boom:
        def __array__(self, *a, **kw):
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        save_npz_atomic(p, {"a": Boom()})
    assert sorted(os.listdir(tmp_path / "sub")) == ["x.npz"]  # old entry intact, no temp left
    with np.load(p) as z:
        np.testing.assert_array_equal(z["a"], np.arange(3))


def test_unwritable_cache_is_a_warning(tmp_path, mesh):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    c = SpectralCache(str(blocker / "cache"))
    with pytest.warns(UserWarning, match="cannot write cache entry"):
        s = c.get(mesh, K)
    assert s.k == K and not c.last_hit


def test_no_cache_dir_computes(mesh):
    c = SpectralCache(None)
    assert c.get(mesh, K).k == K and not c.last_hit


def test_default_cache_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("FMATCH_CACHE", str(tmp_path / "a"))
    assert default_cache_dir() == str(tmp_path / "a")
    monkeypatch.delenv("FMATCH_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert default_cache_dir() == os.path.join(str(tmp_path / "x"), "fmatch")


WRITER = """
import sys
from fmatch_cli.spectral.cache import SpectralCache, _pack, save_npz_atomic
from fmatch_cli.io.mesh import load_mesh
m = load_mesh(sys.argv[1])
c = SpectralCache(sys.argv[2])
s = c.get(m, 20)  # both processes miss and write at about the same time
path = c.path_for(m)
for _ in range(int(sys.argv[3])):  # then keep rewriting the entry while the other reads it
    save_npz_atomic(path, _pack(s))
    assert c.load(path, 20, m) is not None
print("ok")
"""


def test_concurrent_writers_two_processes(tmp_path, sphere):
    """Two processes write the same entry again and again while reading it: every read
    sees a complete entry (no corruption warning) and no temporary file is left."""
    v, f = sphere
    path = write_mesh(tmp_path / "s.off", v * [1, 1.1, 0.9], f)
    cache = tmp_path / "cache"
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONWARNINGS="error::UserWarning")
    procs = [subprocess.Popen([sys.executable, "-c", WRITER, path, str(cache), "30"], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    for p in procs:
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0 and out.strip() == "ok", err
    left = os.listdir(cache)
    assert all(not f.startswith(".tmp-") for f in left), left
    c = SpectralCache(str(cache))
    m = load_mesh(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        c.get(m, 20)
