"""`fmatch preprocess PATH... [--k] [--jobs]`: table, cache hits, warnings, exit codes."""
import os
import shutil

import numpy as np

from conftest import run_cli, write_mesh
from fmatch_cli.spectral.cache import SpectralCache
from fmatch_cli.io.mesh import load_mesh
from fmatch_cli.spectral.preprocess import load_shape, preprocess_files


def test_preprocess_examples_then_hit(tmp_path, example_paths):
    cache = tmp_path / "cache"
    code, out, err = run_cli("preprocess", *example_paths[:2], "--k", 30, "--cache-dir", cache)
    assert code == 0, err
    assert out.count("computed") == 2 and "Traceback" not in err
    for p in example_paths[:2]:
        assert os.path.basename(p) in out
    assert len(os.listdir(cache)) == 2
    code, out, err = run_cli("preprocess", *example_paths[:2], "--k", 30, "--cache-dir", cache)
    assert code == 0 and out.count("hit") == 2, out
    # fewer eigenpairs: still a hit; a folder expands to its meshes
    code, out, _ = run_cli("preprocess", os.path.dirname(example_paths[0]), "--k", 20, "--cache-dir", cache)
    assert code == 0 and out.count("hit") == 2 and out.count("computed") == len(example_paths) - 2


def test_cache_hit_imports_no_scipy_rich_or_torch(tmp_path, example_paths):
    """A cache hit of `fmatch preprocess -q` reads the mesh and checks the entry without importing
    scipy, rich or torch (it stays a fraction of a second)."""
    import subprocess
    import sys

    cache = tmp_path / "cache"
    assert run_cli("preprocess", example_paths[0], "--k", 30, "--cache-dir", cache, "-q")[0] == 0
    argv = ["preprocess", str(example_paths[0]), "--k", "30", "--cache-dir", str(cache), "-q"]
    code = ("import sys\nfrom fmatch_cli.cli import main\n"
            f"try:\n    main({argv!r})\n"
            "except SystemExit as e:\n    assert not e.code, e.code\n"
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'rich', 'torch', 'trimesh'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


def test_parallel_jobs_match_serial(tmp_path, sphere):
    v, f = sphere
    files = [write_mesh(tmp_path / f"s{i}.off", v * [1, 1 + 0.1 * i, 1], f) for i in range(3)]
    code, out, err = run_cli("preprocess", *files, "--k", 20, "--jobs", 2, "--cache-dir", tmp_path / "c2", "-q")
    assert code == 0 and out == "" and err == "", err
    c = SpectralCache(str(tmp_path / "c2"))
    for p in files:
        m = load_mesh(p)
        s = c.get(m, 20)
        assert c.last_hit and s.k == 20 and s.n_vertices == len(v)
    rows = preprocess_files(files, k=20, cache_dir=str(tmp_path / "c2"), jobs=2)
    assert [r["path"] for r in rows] == files and all(r["hit"] and r["error"] is None for r in rows)


def test_repairs_are_warnings_on_stderr(tmp_path, sphere):
    v, f = sphere
    p = write_mesh(tmp_path / "rep.obj", np.vstack([v, [[9.0, 9, 9]]]), np.vstack([f, f[:2]]))
    code, out, err = run_cli("preprocess", p, "--k", 20, "--no-cache")
    assert code == 0, err
    lines = err.strip().splitlines()
    assert len(lines) == 2 and all(ln.startswith("fmatch: warning: ") and "rep.obj" in ln for ln in lines)
    assert "unreferenced" in err and "duplicate" in err
    code, out, err = run_cli("preprocess", p, "--k", 20, "--no-cache", "-q")
    assert code == 0 and out == "" and err == ""


def test_point_cloud_and_non_manifold_preprocess(tmp_path, sphere):
    """A point cloud and a mesh with a non-manifold edge (a third triangle on an edge) both
    preprocess, the latter with a warning that it uses the robust Laplacian."""
    v, f = sphere
    pc = write_mesh(tmp_path / "pc.ply", v)
    code, out, err = run_cli("preprocess", pc, "--k", 20, "--no-cache")
    assert code == 0 and "computed" in out, err
    assert load_mesh(pc).is_point_cloud
    a, b = f[0, 0], f[0, 1]
    far = int(np.argmax(np.linalg.norm(v - v[a], axis=1)))
    nm = write_mesh(tmp_path / "nm.off", v, np.vstack([f, [[a, b, far]]]))
    code, out, err = run_cli("preprocess", nm, "--k", 20, "--no-cache")
    assert code == 0 and "computed" in out, err
    assert "non-manifold edges: using the robust Laplacian" in err
    assert load_mesh(nm).non_manifold and not load_mesh(nm).is_point_cloud


def test_no_meshes_and_bad_options(tmp_path):
    os.makedirs(tmp_path / "empty")
    code, _, err = run_cli("preprocess", tmp_path / "empty")
    assert code == 3 and err.strip().splitlines() == [f"fmatch: error: no mesh files found in {tmp_path / 'empty'}"]
    code, _, err = run_cli("preprocess", tmp_path / "x.off", "--k", 1)
    assert code == 2 and "Traceback" not in err
    code, _, err = run_cli("preprocess", tmp_path / "x.off", "--jobs", 0)
    assert code == 2 and "Traceback" not in err


def test_load_shape_returns_mesh_shape_and_hit(tmp_path, sphere):
    v, f = sphere
    p = write_mesh(tmp_path / "s.off", v, f)
    m, s, hit = load_shape(p, 20, str(tmp_path / "c"))
    assert not hit and s.k == 20 and m.n_vertices == s.n_vertices == len(v)
    m2, s2, hit2 = load_shape(p, 20, str(tmp_path / "c"))
    assert hit2
    np.testing.assert_array_equal(s.evecs, s2.evecs)
    shutil.rmtree(tmp_path / "c")
    _, _, hit3 = load_shape(p, 20, str(tmp_path / "c"))
    assert not hit3
