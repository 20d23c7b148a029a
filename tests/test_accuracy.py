"""Accuracy regression on the benchmark data (FMATCH_DATA): a few pairs of FAUST_r, SMAL_r, the
SHREC'16 cuts and holes with the default matcher, and two pairs with `--method zoomout`.

Each group's mean geodesic error (x100, unit area, Dijkstra: the project's standard evaluation)
must stay within `documented * 1.10 + 0.2` of the documented figure, so a change that breaks a
stage of the matcher (model choice, refinement, deformation, partial placement, anchored map,
adaptation) fails here. Only the command line is used, in subprocesses (the Python internals
move): one `fmatch match --pairs` batch per method (`--jobs 2`, a spectral cache that starts
empty for each test run), then `fmatch eval A B CORR --gt-a ... [--gt-b ...] --json` per pair.
A few minutes on 2 cores: every test is marked `data` and `slow` (`pytest -m "not slow"` skips them).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

pytestmark = [pytest.mark.data, pytest.mark.slow]

MARGIN_FACTOR, MARGIN_ADD = 1.10, 0.2

# Documented per-pair errors x100, copied from bench/results/accuracy.json: rows
# "fmatch (auto model), TTA auto" (python bench/accuracy.py --datasets faust|smal|shrec --model auto
# --methods tta --tta auto --tta-pairs N, i.e. the CLI's defaults) and "fmatch --method zoomout
# (no training)" (python bench/accuracy.py --datasets faust|shrec --methods zoomout ...).
# The comment on each pair is its index in bench/accuracy.py's dataset_pairs(data, name).
# Written here rather than read from accuracy.json at run time: that file is rewritten by every
# benchmark run, and a reference that follows the code could not catch the code's regression;
# moving a documented figure must be a visible edit of this file.
# Each of these switched off pushed a group over its limit (checked at commit 0578069):
# --no-deform and --refine 0 (smal; FAUST_r loses only 0.1-0.2 per pair without the refinement,
# inside the margin), --model smal (faust), --model faust (smal), --no-rigid and --no-anchored
# (shrec_cuts, shrec_holes), --model faust_partial and --tta 0 (shrec_holes).
GROUPS = {
    "faust": ("network", [
        ("tr_reg_080", "tr_reg_087", 2.169),  # 6
        ("tr_reg_080", "tr_reg_097", 2.347),  # 16
        ("tr_reg_081", "tr_reg_087", 2.188),  # 24
        ("tr_reg_081", "tr_reg_090", 1.398),  # 27
    ]),
    "smal": ("network", [
        ("00028740_ferrari", "muybridge_071_04", 1.082),  # 10
        ("Brown-And-White-Akita-Dog_alph", "muybridge_076_04", 2.922),  # 40
        ("hippo_alpha", "muybridge_071_04", 6.225),  # 102
        ("cow2", "hippo_alpha", 3.559),  # 61
    ]),
    "shrec_cuts": ("network", [
        ("cuts_dog_shape_2", "dog", 2.381),  # 10: smal_partial model, anchored map
        ("cuts_michael_shape_1", "michael", 4.639),  # 15: faust_partial model, placed rigidly
        ("cuts_wolf_shape_2", "wolf", 0.055),  # 22: placed rigidly
    ]),
    "shrec_holes": ("network", [
        ("holes_cat_shape_1", "cat", 0.138),  # 0
        ("holes_david_shape_2", "david", 2.487),  # 5: anchored map
        ("holes_michael_shape_2", "michael", 3.745),  # 11
        ("holes_victoria_shape_1", "victoria", 6.723),  # 12: faust_partial, anchored map
    ]),
    "zoomout_faust": ("zoomout", [
        ("tr_reg_081", "tr_reg_085", 1.673),  # 22
    ]),
    "zoomout_shrec_cuts": ("zoomout", [
        ("cuts_centaur_shape_2", "centaur", 0.000),  # 4: placed rigidly, then nearest vertices
    ]),
}


def pair_files(data, group, a, b):
    """(mesh A, mesh B, ground truth on A, ground truth on B or None) as bench/accuracy.py reads
    them: FAUST_r / SMAL_r .vts vertex lists (1-based); SHREC'16 partial A -> null/<class>.off
    with A's .baryc_gt (each vertex of A -> the heaviest corner of its face on B)."""
    if "shrec" in group:
        kind = a.split("_")[0]
        path_a = os.path.join(data, "SHREC16", kind, a + ".off")
        return path_a, os.path.join(data, "SHREC16", "null", b + ".off"), path_a[:-4] + ".baryc_gt", None
    root = os.path.join(data, "SMAL_r" if "smal" in group else "FAUST_r")
    return (os.path.join(root, "off", a + ".off"), os.path.join(root, "off", b + ".off"),
            os.path.join(root, "corres", a + ".vts"), os.path.join(root, "corres", b + ".vts"))


def fmatch(*args) -> str:
    """stdout of `python -m fmatch_cli ARGS` in a subprocess; fails the test on a non-zero exit."""
    cmd = [sys.executable, "-m", "fmatch_cli", *map(str, args)]
    env = dict(os.environ, OPENBLAS_NUM_THREADS=os.environ.get("OPENBLAS_NUM_THREADS", "1"))
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1200)
    if proc.returncode:
        pytest.fail(f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    return proc.stdout


def pair_error(path_a, path_b, gt_a, gt_b, map_path) -> float:
    """Mean geodesic error x100 of the map file A -> B, by `fmatch eval A B CORR --json`."""
    gt = ["--gt-a", gt_a] + (["--gt-b", gt_b] if gt_b else [])
    return json.loads(fmatch("eval", path_a, path_b, map_path, *gt, "--json", "--quiet"))["summary"]["mean_error_x100"]


def map_file(out_dir, path_a, path_b) -> str:
    """Where `fmatch match --pairs` writes the map A -> B: OUT_DIR/<stem of A>__<stem of B>.txt."""
    a, b = (os.path.splitext(os.path.basename(p))[0] for p in (path_a, path_b))
    return os.path.join(out_dir, f"{a}__{b}.txt")


def batch_errors(data, method, out_dir, cache):
    """{group: [per-pair error x100]} of every group of `method`: one `fmatch match --pairs` batch
    into out_dir, then the maps evaluated two at a time."""
    rows = [(g, pair_files(data, g, a, b)) for g, (m, pairs) in GROUPS.items() if m == method for a, b, _ in pairs]
    missing = [p for _, files in rows for p in files if p and not os.path.isfile(p)]
    if missing:
        pytest.skip(f"benchmark data incomplete at {data}: {missing[0]} is missing")
    os.makedirs(out_dir)
    pairs_file = os.path.join(out_dir, "pairs.txt")
    with open(pairs_file, "w") as fh:
        fh.writelines(f"{files[0]} {files[1]}\n" for _, files in rows)
    fmatch("match", "--pairs", pairs_file, "--out-dir", out_dir, "--jobs", 2, "--quiet", "--cache-dir", cache,
           *(["--method", "zoomout"] if method == "zoomout" else []))
    with ThreadPoolExecutor(2) as pool:
        errors = list(pool.map(lambda f: pair_error(*f, map_file(out_dir, *f[:2])), [f for _, f in rows]))
    out = {}
    for (g, _), e in zip(rows, errors):
        out.setdefault(g, []).append(e)
    return out


@pytest.fixture(scope="module")
def spectral_cache(tmp_path_factory):
    """A cache folder that starts empty in each test run (the results must not need a warm one)."""
    return str(tmp_path_factory.mktemp("spectral-cache"))


@pytest.fixture(scope="module")
def network_errors(fmatch_data, spectral_cache, tmp_path_factory):
    return batch_errors(fmatch_data, "network", str(tmp_path_factory.mktemp("maps") / "network"), spectral_cache)


@pytest.fixture(scope="module")
def zoomout_errors(fmatch_data, spectral_cache, tmp_path_factory):
    return batch_errors(fmatch_data, "zoomout", str(tmp_path_factory.mktemp("maps") / "zoomout"), spectral_cache)


@pytest.mark.parametrize("group", list(GROUPS))
def test_mean_error_within_margin_of_documented(group, request):
    method, pairs = GROUPS[group]
    measured = request.getfixturevalue(f"{method}_errors")[group]
    documented = float(np.mean([doc for _, _, doc in pairs]))
    limit = documented * MARGIN_FACTOR + MARGIN_ADD
    detail = ", ".join(f"{a} -> {b}: {e:.3f} (documented {doc:.3f})" for (a, b, doc), e in zip(pairs, measured))
    assert np.mean(measured) <= limit, (
        f"{group}: mean error x100 {np.mean(measured):.3f} > {limit:.3f} (documented {documented:.3f} "
        f"* {MARGIN_FACTOR} + {MARGIN_ADD}); per pair: {detail}")
