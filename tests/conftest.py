"""Shared test fixtures: small generated meshes, the example meshes, mesh writers, the CLI.

Everything here is fast and offline. Research data (FMATCH_DATA; fallback: shared/data beside
the repository) is only reached through the `fmatch_data` fixture, which skips
the test where it is absent; never copy it into the repository.
"""
from __future__ import annotations

import io
import os
import warnings
from contextlib import redirect_stderr, redirect_stdout

import numpy as np
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLES = os.path.join(REPO, "examples", "meshes")


# ----------------------------------------------------------------------------- meshes


def icosphere(subdivisions=3, radius=1.0):
    """(vertices (n, 3) float64, faces (m, 3) int64) of trimesh's icosphere."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(s.vertices, dtype=np.float64), np.asarray(s.faces, dtype=np.int64)


def grid(nx=20, ny=20, jitter=0.0, seed=0):
    """A triangulated unit square in the z = 0 plane, optionally with jittered interior."""
    x, y = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny))
    v = np.stack([x.ravel(), y.ravel(), np.zeros(nx * ny)], 1)
    if jitter:
        rng = np.random.default_rng(seed)
        inner = (v[:, 0] > 0) & (v[:, 0] < 1) & (v[:, 1] > 0) & (v[:, 1] < 1)
        v[inner, :2] += rng.uniform(-jitter, jitter, (inner.sum(), 2)) / max(nx, ny)
    i = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, 1:].ravel(), i[1:, :-1].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return v, f


def off_text(v, f=()):
    out = ["OFF", f"{len(v)} {len(f)} 0"]
    out += ["%.17g %.17g %.17g" % tuple(x) for x in v]
    out += [" ".join([str(len(x))] + [str(int(i)) for i in x]) for x in f]
    return "\n".join(out) + "\n"


def obj_text(v, f=()):
    return "".join("v %.17g %.17g %.17g\n" % tuple(x) for x in v) + \
        "".join("f " + " ".join(str(int(i) + 1) for i in x) + "\n" for x in f)


def ply_text(v, f=()):
    head = ["ply", "format ascii 1.0", f"element vertex {len(v)}", "property double x",
            "property double y", "property double z"]
    if len(f):
        head += [f"element face {len(f)}", "property list uchar int vertex_indices"]
    head.append("end_header")
    body = ["%.17g %.17g %.17g" % tuple(x) for x in v]
    body += [" ".join([str(len(x))] + [str(int(i)) for i in x]) for x in f]
    return "\n".join(head + body) + "\n"


def ply_binary(v, f=(), endian="<"):
    name = "binary_little_endian" if endian == "<" else "binary_big_endian"
    head = ["ply", f"format {name} 1.0", f"element vertex {len(v)}", "property float x",
            "property float y", "property float z"]
    if len(f):
        head += [f"element face {len(f)}", "property list uchar int vertex_indices"]
    head.append("end_header")
    out = ("\n".join(head) + "\n").encode() + np.asarray(v, endian + "f4").tobytes()
    for x in f:
        out += np.uint8(len(x)).tobytes() + np.asarray(x, endian + "i4").tobytes()
    return out


def stl_binary(v, f):
    rec = np.zeros(len(f), np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]))
    rec["v"] = np.asarray(v)[np.asarray(f)]
    return b"\0" * 80 + np.uint32(len(f)).tobytes() + rec.tobytes()


def stl_text(v, f):
    out = ["solid t"]
    for x in f:
        out += ["facet normal 0 0 0", " outer loop"]
        out += ["  vertex %.9g %.9g %.9g" % tuple(v[i]) for i in x]
        out += [" endloop", "endfacet"]
    return "\n".join(out + ["endsolid t"]) + "\n"


WRITERS = {".off": off_text, ".obj": obj_text, ".ply": ply_text, ".stl": stl_text}


def write_mesh(path, v, f=(), fmt=None):
    """Write (v, f) to `path` in the format of its extension (or `fmt`: 'ply-binary',
    'ply-binary-be', 'stl-binary'); returns the path as str."""
    path = str(path)
    ext = os.path.splitext(path)[1].lower()
    if fmt == "ply-binary":
        data = ply_binary(v, f)
    elif fmt == "ply-binary-be":
        data = ply_binary(v, f, ">")
    elif fmt == "stl-binary":
        data = stl_binary(v, f)
    else:
        data = WRITERS[ext](v, f).encode()
    with open(path, "wb") as fh:
        fh.write(data)
    return path


def write_bytes(path, data):
    path = str(path)
    with open(path, "wb") as fh:
        fh.write(data if isinstance(data, bytes) else data.encode())
    return path


@pytest.fixture(scope="session")
def sphere():
    """Unit icosphere, 642 vertices."""
    return icosphere(3)


@pytest.fixture(scope="session")
def fine_sphere():
    """Unit icosphere, 2562 vertices."""
    return icosphere(4)


@pytest.fixture(scope="session")
def example_paths():
    """The example meshes shipped in examples/meshes (3k-vertex humans, OBJ)."""
    paths = sorted(os.path.join(EXAMPLES, f) for f in os.listdir(EXAMPLES) if f.endswith(".obj"))
    assert paths, "examples/meshes is empty"
    return paths


@pytest.fixture(scope="session")
def example_mesh(example_paths):
    """The first example mesh as a validated `Mesh`."""
    from fmatch_cli.io.mesh import load_mesh

    return load_mesh(example_paths[0])


@pytest.fixture(scope="session")
def env(tmp_path_factory):
    """Three 642-vertex spheres (s0-s2.obj), a tiny model trained one step on them (k = 30),
    their spectral cache, an identity map s0 -> s1 and a regular file (to put outputs under)."""
    from fmatch_cli.train.trainer import Trainer
    from test_train import small_cfg, write_spheres

    tmp = str(tmp_path_factory.mktemp("fmatch-env"))
    shapes = os.path.join(tmp, "shapes")
    os.makedirs(shapes)
    files = write_spheres(shapes)
    cache = os.path.join(tmp, "cache")
    model = os.path.join(tmp, "tiny.pt")
    Trainer(files, small_cfg(1), model, cache_dir=cache, log=lambda *a: None).run()  # caches k=30 too
    good_map = os.path.join(tmp, "good.txt")
    np.savetxt(good_map, np.arange(642), fmt="%d")
    afile = os.path.join(tmp, "afile")
    with open(afile, "w") as fh:
        fh.write("a regular file\n")
    return dict(tmp=tmp, files=files, a=files[0], b=files[1], cache=cache, model=model, map=good_map, afile=afile)


# ----------------------------------------------------------------------------- images


def png_pixels(path) -> np.ndarray:
    """The decoded RGB pixels (h, w, 3) in [0, 1] of a PNG file (fails on anything else)."""
    from PIL import Image

    with Image.open(path) as im:
        assert im.format == "PNG", im.format
        return np.asarray(im.convert("RGB"), dtype=np.float64) / 255.0


def drawn(pixels, background=1.0) -> np.ndarray:
    """(h, w) mask of the pixels that differ from the (white) background."""
    return np.abs(pixels - background).max(axis=-1) > 0.05


def coloured(pixels) -> np.ndarray:
    """(h, w) mask of clearly non-grey pixels (a plotted colour, not text or axes)."""
    return pixels.max(axis=-1) - pixels.min(axis=-1) > 0.2


# ----------------------------------------------------------------------------- data, CLI


def data_root() -> str:
    """FMATCH_DATA, or ../shared/data next to the repository."""
    return os.environ.get("FMATCH_DATA") or os.path.join(os.path.dirname(REPO), "shared", "data")


@pytest.fixture(scope="session")
def fmatch_data():
    """The benchmark data folder (see data_root); skips the test where it is absent. Tests that
    use it carry the `data` marker (added here when missing), so CI can count them."""
    path = data_root()
    if not os.path.isdir(path):
        pytest.skip(f"benchmark data not found at {path} (set FMATCH_DATA)")
    return path


def pytest_collection_modifyitems(config, items):
    for item in items:
        if "fmatch_data" in getattr(item, "fixturenames", ()) and item.get_closest_marker("data") is None:
            item.add_marker(pytest.mark.data)


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """One line that says how many data-dependent tests ran and how many were skipped."""
    outcome = {}
    for key in ("passed", "failed", "error", "skipped"):
        for rep in terminalreporter.stats.get(key, []):
            if "data" in getattr(rep, "keywords", {}):
                # a test that got past setup is 'run' whatever its outcome; a skip anywhere is a skip
                prev = outcome.get(rep.nodeid)
                outcome[rep.nodeid] = "skipped" if key == "skipped" or prev == "skipped" else "run"
    if outcome:
        run = sum(v == "run" for v in outcome.values())
        terminalreporter.write_line(f"data tests: {run} run, {len(outcome) - run} skipped "
                                    f"(FMATCH_DATA={data_root()})")


def run_cli(*args):
    """Run `fmatch ARGS` in-process through fmatch_cli.cli.main: (exit code, stdout, stderr).

    Any exception other than SystemExit propagates (it would be a traceback for a user).
    """
    from fmatch_cli import cli

    out, err = io.StringIO(), io.StringIO()
    old = warnings.showwarning
    code = 0
    try:
        with redirect_stdout(out), redirect_stderr(err):
            try:
                cli.main([str(a) for a in args])
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        warnings.showwarning = old
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="session")
def example_spectra(tmp_path_factory):
    """SpectralShape (k = 200) of the example humans rest and run01 (same vertex order: the ground
    truth between them is the identity), preprocessed once into a temporary cache."""
    from fmatch_cli.spectral.preprocess import load_shape

    cache = str(tmp_path_factory.mktemp("spectra"))
    return [load_shape(os.path.join(EXAMPLES, f), 200, cache)[1] for f in ("human_rest_3k.obj", "human_run01_3k.obj")]
