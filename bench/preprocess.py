"""Preprocessing benchmark: `fmatch preprocess` cost (k=200) at ~5k, ~50k and ~200k vertices.

    python bench/preprocess.py [--runs 3] [--k 200] [--source MESH] [--sizes 5k,50k,200k]
                               [--write BENCHMARKS.md]

The meshes are made from the CC0 human (--source, or FMATCH_BENCH_MESH; default
examples/meshes/full/human_rest.obj in the repository, 13k vertices):
decimated with libigl to ~5k, midpoint-subdivided once (~53k) and twice (~214k), and
written as OBJ to a temporary folder (never into the repository).

Each run is a fresh process (so peak memory, ru_maxrss, is that run's alone) doing what
`fmatch preprocess FILE` does for one file with an empty cache: read + validate, the
spectral stage, the cache write; then five cache hits (read + validate + cache load).
Then five whole `fmatch preprocess FILE -q` processes on a cache hit, and five of `fmatch --help`.
Reported: the median (and range) over the runs of the cold time, the per-stage split of
the median run, the peak RSS, the median hit time. With --write the "## Preprocessing"
section of BENCHMARKS.md is replaced (other sections are kept).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_MESH = os.path.join(REPO, "examples", "meshes", "full", "human_rest.obj")
TARGETS = {"5k": 3.0, "200k": 120.0}  # seconds
MEM_TARGET_MB = 4096
HIT_TARGET = 0.2
PROCESS_TARGET = 0.3  # a whole `fmatch preprocess -q` process on a hit, and `fmatch --help`


NOTES = """\
Where the time goes: nearly all of it is the 200 eigenpairs. They come from shift-invert
Lanczos: W + sigma M is factored once by SuperLU in symmetric mode without pivoting (the
matrix is positive definite, so pivoting only costs time), and a thick-restart block Lanczos
(block 8, `spectral.block_lanczos`) orthogonalises with matrix-matrix (BLAS3) products; it
agrees with scipy's `eigsh` to 1e-9 in the eigenvalues. `eigsh` with k = 200 keeps 401
Lanczos vectors and re-orthogonalises each new one with matrix-vector products, memory-bound
on an n x 401 basis: 7.4 s on the 13k mesh against 2.9 s (`spectral.eigenbasis(..., method=
"arpack")` and `"block"`, one run each, AMD EPYC). Of the remaining time,
about 55 % is triangular solves (~576 right-hand sides) and 40 % orthogonalisation. The
Laplacian is built once, and edges and faces are de-duplicated with integer keys. The 200k
cache hit is dominated by parsing the 214k-vertex OBJ text.
"""


def make_meshes(source, folder, sizes):
    import igl
    import numpy as np
    import trimesh

    m = trimesh.load(source, process=False)
    v, f = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
    out = {}
    for name in sizes:
        if name == "5k":
            r = igl.decimate(v, f, 10000)
            mv, mf = np.asarray(r[0]), np.asarray(r[1])
        elif name == "13k":
            mv, mf = v, f
        elif name == "50k":
            mv, mf = trimesh.remesh.subdivide(v, f)
        elif name == "200k":
            mv, mf = trimesh.remesh.subdivide(*trimesh.remesh.subdivide(v, f))
        else:
            raise SystemExit(f"unknown size {name} (use 5k, 13k, 50k, 200k)")
        path = os.path.join(folder, f"human_{name}.obj")
        with open(path, "w") as fh:
            fh.write("".join("v %.9g %.9g %.9g\n" % tuple(x) for x in mv))
            fh.write("".join("f %d %d %d\n" % tuple(x + 1) for x in mf))
        out[name] = (path, len(mv), len(mf))
    return out


def child(path, k, cache_dir, hits):
    """One cold run + `hits` cache hits in this process; prints a JSON line."""
    import resource

    from fmatch_cli.spectral import cache as cache_mod
    from fmatch_cli.spectral import preprocess as pre
    from fmatch_cli.spectral import basis as spectral

    stages = {}

    def timed(mod, name, label):
        fn = getattr(mod, name)

        def wrap(*a, **kw):
            t = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                stages[label] = stages.get(label, 0.0) + time.perf_counter() - t
        setattr(mod, name, wrap)

    timed(pre, "load_mesh", "read+validate")
    timed(spectral, "laplacian", "laplacian")
    timed(spectral, "eigenbasis", "eigenpairs")
    timed(spectral, "gradient_operators", "gradients")
    timed(spectral, "wks", "wks")
    timed(cache_mod, "save_npz_atomic", "cache write")
    t = time.perf_counter()
    mesh, shape, hit = pre.load_shape(path, k, cache_dir)
    cold = time.perf_counter() - t
    assert not hit and shape.k == k
    cold_stages = dict(stages)
    times = []
    for _ in range(hits):
        t = time.perf_counter()
        _, s2, hit = pre.load_shape(path, k, cache_dir)
        times.append(time.perf_counter() - t)
        assert hit and s2.k == k
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    print(json.dumps(dict(cold=cold, hit=statistics.median(times), stages=cold_stages, rss_mb=rss,
                          n=shape.n_vertices)))


def run_child(path, k, hits):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    with tempfile.TemporaryDirectory(prefix="fmatch-bench-cache-") as cache:
        p = subprocess.run([sys.executable, os.path.abspath(__file__), "--child", path, "--k", str(k),
                            "--cache", cache, "--hits", str(hits)], capture_output=True, text=True, env=env)
    if p.returncode != 0:
        raise SystemExit(f"benchmark child failed:\n{p.stderr}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def process_seconds(args, runs=5) -> float:
    """Median wall time of `python -m fmatch_cli ARGS` in a fresh process (start-up and imports
    included), over `runs` runs. Byte-code is cached, as for an installed package (a set
    PYTHONDONTWRITEBYTECODE would recompile fmatch's modules in every run)."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "fmatch_cli", *args], capture_output=True, text=True, env=env)
        times.append(time.perf_counter() - t)
        if p.returncode != 0:
            raise SystemExit(f"fmatch {' '.join(args)} failed:\n{p.stderr}")
    return statistics.median(times)


def process_hit(path, k) -> float:
    """`process_seconds` of `fmatch preprocess PATH -q` on a cache hit (the entry written first)."""
    with tempfile.TemporaryDirectory(prefix="fmatch-bench-cache-") as cache:
        args = ["preprocess", path, "--k", str(k), "--cache-dir", cache, "-q"]
        process_seconds(args, runs=1)
        return process_seconds(args)


def git_commit() -> str:
    """The repository's HEAD commit (short), named in the section's first line."""
    try:
        out = subprocess.run(["git", "-C", REPO, "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    except OSError:
        return "not recorded"
    return out.stdout.strip() or "not recorded"


def machine():
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for ln in fh:
                if ln.startswith("model name"):
                    cpu = ln.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    mem = ""
    try:
        with open("/proc/meminfo") as fh:
            mem = f", {int(fh.readline().split()[1]) / 2 ** 20:.0f} GiB RAM"
    except (OSError, ValueError, IndexError):
        pass
    return f"{cpu}, {os.cpu_count()} cores{mem}; Python {platform.python_version()}, 1 BLAS thread"


def write_section(md_path, text):
    head = "## Preprocessing"
    old = ""
    if os.path.exists(md_path):
        with open(md_path) as fh:
            old = fh.read()
    if head in old:
        a = old.index(head)
        b = old.find("\n## ", a + len(head))
        new = old[:a] + text.rstrip() + "\n" + ("" if b < 0 else old[b:])
    else:
        new = (old.rstrip() + "\n\n" if old.strip() else "# Benchmarks\n\n") + text.rstrip() + "\n"
    with open(md_path, "w") as fh:
        fh.write(new)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--k", type=int, default=200)
    ap.add_argument("--sizes", default="5k,50k,200k")
    ap.add_argument("--source", default=os.environ.get("FMATCH_BENCH_MESH", DEFAULT_MESH),
                    help="mesh to decimate / subdivide [default: $FMATCH_BENCH_MESH or the 13k example]")
    ap.add_argument("--write", default=None, help="BENCHMARKS.md to update")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--cache", help=argparse.SUPPRESS)
    ap.add_argument("--hits", type=int, default=5, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args.child, args.k, args.cache, args.hits)
    if not os.path.exists(args.source):
        print(f"source mesh {args.source} not found (set FMATCH_BENCH_MESH); nothing to do")
        return
    command = "python bench/preprocess.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    sizes = args.sizes.split(",")
    rows = []
    with tempfile.TemporaryDirectory(prefix="fmatch-bench-") as tmp:
        meshes = make_meshes(args.source, tmp, sizes)
        for name in sizes:
            path, nv, nf = meshes[name]
            runs = [run_child(path, args.k, 5) for _ in range(args.runs)]
            cold = [r["cold"] for r in runs]
            med = sorted(runs, key=lambda r: r["cold"])[len(runs) // 2]
            row = dict(size=name, vertices=nv, faces=nf, cold=statistics.median(cold), lo=min(cold),
                       hi=max(cold), rss=max(r["rss_mb"] for r in runs),
                       hit=statistics.median(r["hit"] for r in runs), process_hit=process_hit(path, args.k),
                       stages=med["stages"])
            rows.append(row)
            print(json.dumps(row), flush=True)
    help_s = process_seconds(["--help"])
    lines = ["## Preprocessing", "",
             f"`{command}` ({time.strftime('%Y-%m-%d')}, commit {git_commit()}; {machine()}). One fresh process per run, "
             f"empty cache: read + validate + spectral stage (k={args.k}) + cache write, as "
             f"`fmatch preprocess FILE`; median of {args.runs} runs (range); peak RSS = ru_maxrss of "
             "the run; cache hit = read + validate + load of the cached entry, median of 5 per run; "
             "process hit = a whole `fmatch preprocess FILE -q` process on a cache hit (start-up and "
             "imports included), median of 5. "
             "Meshes: the CC0 human (13k vertices) decimated (libigl) or midpoint-subdivided.", "",
             "| mesh | vertices | faces | cold (s) | range (s) | peak RSS (MB) | cache hit (s) | process hit (s) "
             "| target |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |"]
    for r in rows:
        goals = []
        if r["size"] in TARGETS:
            goals.append(f"cold <= {TARGETS[r['size']]:g} s: {'ok' if r['cold'] <= TARGETS[r['size']] else 'MISSED'}")
        if r["size"] == "200k":
            goals.append(f"RSS <= 4 GB: {'ok' if r['rss'] <= MEM_TARGET_MB else 'MISSED'}")
        if r["size"] == sizes[0]:
            goals.append(f"hit <= {HIT_TARGET:g} s: {'ok' if r['hit'] <= HIT_TARGET else 'MISSED'}")
            goals.append(f"process hit <= {PROCESS_TARGET:g} s: "
                         f"{'ok' if r['process_hit'] <= PROCESS_TARGET else 'MISSED'}")
        lines.append(f"| human_{r['size']} | {r['vertices']} | {r['faces']} | {r['cold']:.2f} | "
                     f"{r['lo']:.2f}-{r['hi']:.2f} | {r['rss']:.0f} | {r['hit']:.3f} | {r['process_hit']:.2f} | "
                     f"{'; '.join(goals)} |")
    lines += ["", f"`fmatch --help`, a whole process: {help_s:.2f} s (median of 5; target <= {PROCESS_TARGET:g} s: "
              f"{'ok' if help_s <= PROCESS_TARGET else 'MISSED'})."]
    lines += ["", "Stage split of the median run (s):", "",
              "| mesh | " + " | ".join(rows[0]["stages"]) + " |",
              "| --- |" + " ---: |" * len(rows[0]["stages"])]
    for r in rows:
        lines.append(f"| human_{r['size']} | " + " | ".join(f"{r['stages'].get(s, 0):.2f}" for s in rows[0]["stages"])
                     + " |")
    text = "\n".join(lines) + "\n\n" + NOTES
    print(text)
    if args.write:
        write_section(args.write, text)


if __name__ == "__main__":
    main()
