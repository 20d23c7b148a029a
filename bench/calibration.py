"""Confidence calibration of the default `fmatch match` on other-source validation pairs.

    python bench/calibration.py [--data DIR] [--kinds faust,smal] [--per-kind 8] [--ways W,...]
        [--label after] [--src DIR] [--set KEY=VALUE ...] [--max-pairs N] [--out JSON]
    python bench/calibration.py --src OLD/src --label before          # an older checkout's code
    python bench/calibration.py --markdown-only [--label NAME]              # tables from the json
    python bench/calibration.py --part 1/2 & python bench/calibration.py --part 2/2; \
        python bench/calibration.py --merge-parts                         # one run in two processes

Pairs are made of training shapes only (FAUST_r tr_reg_000-079, subject = index // 10; SMAL_r
train.txt), deterministic and seeded. Per kind --per-kind evenly spaced shapes A are remade in
each of these ways, and each remade A is matched to a different training shape B of its kind
(FAUST_r: tr_reg index + 13 mod 80, another subject; SMAL_r: the next shape of train.txt):

    decimate_third  igl.decimate to a third of its faces
    decimate_half   decimated to half (bench/model_choice.py's "decimate")
    subdivide       midpoint-subdivided once (model_choice's "subdivide", about 20k vertices)
    anisotropic     stretched 4x along x, decimated to half, stretched back (model_choice's)
    density         the faces above the median height (y) split in 4, their neighbours bisected
                    so the mesh stays closed (red-green): one half 4x as dense as the other
    noise           every coordinate moved by Gaussian noise of sd 0.3% of sqrt(area)
    turn            a random rotation, scaled by 37 and moved

with two more groups: plain (the original A to the same B: the reference row) and flip (10
FAUST_r shapes mirrored, x -> -x with the faces reversed so they stay wound outward, each to its
+13 shape; its error is reported against the ground truth and, as error_sym, against the
symmetric ground truth, .sym.vts, as data: flip pairs are left out of the calibration table).

Ground truth of a remade A: the remade vertices are taken back to A's original frame (the turn
inverted) and each template point k of A's .vts, original vertex vA[k], is the remade vertex
nearest to it (scipy cKDTree), compared through the map with vB[k] of B's .vts. gt_offset is the
mean distance from vA[k] to that vertex (x100 / sqrt(area)): the ground truth's own slack.
Error: mean geodesic error x100 on B (fmatch_cli.evaluate, Dijkstra, as bench/accuracy.py).

The pipeline runs in-process: one Matcher("auto", settings=--set ...) over all pairs, with an
empty spectral cache folder of its own unless --cache-dir. --src puts another checkout's src
first on sys.path before fmatch_cli is imported (this folder's helpers are still used), so the
same pairs measure older code. Per pair: group, kind, a, b, model, confidence, error, seconds
(res.seconds["total"]), tta_stop and more, into bench/results/calibration.json under --label
(written after every pair). Printed: per label a calibration table by confidence bin, the two
rule checks (>= 0.8: error < 5 on at least 95% of pairs; no error > 15 at >= 0.5), a table per
group and, with two or more labels, the groups side by side.
"""
from __future__ import annotations

import argparse
import collections
import hashlib
import json
import os
import re
import subprocess
import sys
import tempfile
import time
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
WAYS = ("plain", "decimate_third", "decimate_half", "subdivide", "anisotropic", "density", "noise", "turn", "flip")
REMADE = WAYS[1:-1]
BINS = ((0.0, 0.5), (0.5, 0.8), (0.8, 1.0))
GOOD, BAD = 5.0, 15.0  # the rules: >= 0.8 -> error < GOOD on 95% of pairs; error > BAD never at >= 0.5
TURN_SCALE, TURN_SHIFT = 37.0, np.array([5.0, -2.0, 1.0])


def _src_arg(argv) -> str:
    """--src of argv (read before argparse: it decides what is imported) or this repository's src."""
    for i, a in enumerate(argv):
        if a == "--src" and i + 1 < len(argv):
            return os.path.abspath(argv[i + 1])
        if a.startswith("--src="):
            return os.path.abspath(a.split("=", 1)[1])
    return os.path.abspath(os.path.join(HERE, "..", "src"))


SRC = _src_arg(sys.argv[1:])
sys.path.insert(0, SRC)
import fmatch_cli  # noqa: E402,F401  the --src package first: the helpers below import into it

sys.path.insert(1, HERE)
from accuracy import _orig_verts, cpu_name, settings_of, subset  # noqa: E402


# ----------------------------------------------------------------------------- pairs


def training_shapes(data, kind) -> list:
    if kind == "faust":
        return [os.path.join(data, "FAUST_r", "off", f"tr_reg_{i:03d}.off") for i in range(80)]
    with open(os.path.join(data, "SMAL_r", "train.txt")) as fh:
        return [os.path.join(data, "SMAL_r", "off", ln.strip() + ".off") for ln in fh if ln.strip()]


def partner(shapes, kind, i) -> str:
    """B for A = shapes[i]: another subject for FAUST_r (index + 13 mod 80), the next shape for SMAL_r."""
    return shapes[(i + 13) % len(shapes)] if kind == "faust" else shapes[(i + 1) % len(shapes)]


def build_pairs(data, kinds, per_kind, ways, flips=10) -> list:
    """[dict(group, kind, a, b, index, seed)]: the pairs to remake and match (module docstring)."""
    out = []
    for ki, kind in enumerate(kinds):
        shapes = training_shapes(data, kind)
        picks = np.linspace(0, len(shapes) - 1, per_kind).astype(int)
        for wi, way in enumerate(WAYS[:-1]):
            if way in ways:
                out += [dict(group=way, kind=kind, a=shapes[i], b=partner(shapes, kind, i), index=int(i),
                             seed=[ki, int(i), wi]) for i in picks]
    if "flip" in ways and "faust" in kinds:
        shapes = training_shapes(data, "faust")
        out += [dict(group="flip", kind="faust", a=shapes[i], b=partner(shapes, "faust", i), index=int(i),
                     seed=[0, int(i), len(WAYS) - 1]) for i in np.linspace(0, 79, flips).astype(int)]
    return out


def a_name(pair) -> str:
    """The file name of the pair's A as matched: the original for plain, else its remade copy's."""
    stem = os.path.splitext(os.path.basename(pair["a"]))[0]
    return os.path.basename(pair["a"]) if pair["group"] == "plain" else f"{stem}_{pair['group']}.obj"


def split_upper(v, f):
    """(v, f) with the faces whose centroid lies above the median height (y) split in four and
    each face with one split edge bisected (red-green: a face with two gets its third too), so
    the mesh stays closed and wound as it was."""
    f = np.asarray(f, dtype=np.int64)
    c = v[f][:, :, 1].mean(1)
    corner = np.sort(f[:, [[0, 1], [1, 2], [2, 0]]], axis=2).reshape(-1, 2)
    edges, inv = np.unique(corner, axis=0, return_inverse=True)
    eid = inv.reshape(-1, 3)
    marked = np.zeros(len(edges), bool)
    marked[eid[c > np.median(c)]] = True
    while True:  # closure: a face with two split edges has its third split too
        two = marked[eid].sum(1) == 2
        if not two.any():
            break
        marked[eid[two]] = True
    mid = np.full(len(edges), -1)
    mid[marked] = len(v) + np.arange(marked.sum())
    v = np.vstack([v, v[edges[marked]].mean(1)])
    a, b, cc = f.T
    m0, m1, m2 = mid[eid].T
    k = marked[eid]
    n = k.sum(1)
    new = [f[n == 0]]
    s = n == 3
    new += [np.c_[a, m0, m2][s], np.c_[m0, b, m1][s], np.c_[m2, m1, cc][s], np.c_[m0, m1, m2][s]]
    for j, halves in ((0, ((a, m0, cc), (m0, b, cc))), (1, ((a, b, m1), (a, m1, cc))), (2, ((a, b, m2), (m2, b, cc)))):
        s = (n == 1) & k[:, j]
        new += [np.stack(t, 1)[s] for t in halves]
    return v, np.vstack(new)


def remake(pair, folder, base_seed=0):
    """The remade A of pair written into folder as .obj: (path, its vertices in A's original frame,
    the file's sha1 prefix). plain: A's own file."""
    import igl
    import trimesh

    from fmatch_cli.geometry.rigid import random_rotation
    from model_choice import remade

    way, a = pair["group"], pair["a"]
    if way == "plain":
        return a, None, None
    rng = np.random.default_rng([base_seed] + pair["seed"])
    mesh = trimesh.load(a, process=False)
    v, f = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces)
    if way in ("decimate_half", "subdivide", "anisotropic"):  # bench/model_choice.py's remakes
        how = {"decimate_half": "decimate"}.get(way, way)
        with tempfile.TemporaryDirectory() as tmp:
            made = trimesh.load(remade(a, how, tmp, seed=0), process=False)
        v, f = np.asarray(made.vertices, dtype=np.float64), np.asarray(made.faces)
    elif way == "decimate_third":
        v, f = igl.decimate(np.asfortranarray(v), np.asfortranarray(f.astype(np.int32)), len(f) // 3)[:2]
    elif way == "density":
        v, f = split_upper(v, f)
    elif way == "noise":
        v = v + rng.normal(0.0, 0.003 * np.sqrt(mesh.area), v.shape)
    elif way == "turn":
        rot = random_rotation(rng)
        v = TURN_SCALE * v @ rot.T + TURN_SHIFT
    elif way == "flip":
        v, f = v * [-1.0, 1.0, 1.0], np.asarray(f)[:, ::-1]
    out = os.path.join(folder, a_name(pair))
    trimesh.Trimesh(v, f, process=False).export(out)
    with open(out, "rb") as fh:
        sha = hashlib.sha1(fh.read()).hexdigest()[:12]
    if way == "turn":  # invert the transform of the file's (rounded) coordinates
        v = (np.asarray(trimesh.load(out, process=False).vertices) - TURN_SHIFT) @ rot / TURN_SCALE
    elif way == "flip":
        v = v * [-1.0, 1.0, 1.0]  # index for index: vertex i is A's vertex i, mirrored
    return out, v, sha


def truth(pair, remade_v):
    """(gt_a on the remade A, gt_b, gt_b of the symmetric ground truth or None, gt_offset): for each
    template point k the remade vertex nearest to A's vA[k] (cKDTree), and vB[k]."""
    import trimesh
    from scipy.spatial import cKDTree

    from fmatch_cli.io.map_files import read_vertex_list

    def corres(path, ext=".vts"):
        root, name = os.path.dirname(os.path.dirname(path)), os.path.splitext(os.path.basename(path))[0]
        p = os.path.join(root, "corres", name + ext)
        return read_vertex_list(p) if os.path.exists(p) else None

    va, vb = corres(pair["a"]), corres(pair["b"])
    sym = corres(pair["b"], ".sym.vts") if pair["group"] == "flip" else None
    if remade_v is None or pair["group"] == "flip":  # the same vertices
        return va, vb, sym, 0.0
    orig = trimesh.load(pair["a"], process=False)
    d, gt_a = cKDTree(remade_v).query(np.asarray(orig.vertices)[va])
    return gt_a, vb, sym, float(d.mean() / np.sqrt(orig.area) * 100)


# ----------------------------------------------------------------------------- measuring


def code_of(src) -> str:
    """The commit of the checkout holding src, '+dirty' where its src differs from it."""
    def git(*a):
        try:
            return subprocess.run(["git", "-C", src, *a], capture_output=True, text=True).stdout.strip()
        except OSError:
            return ""
    head = git("rev-parse", "--short", "HEAD")
    if not head:
        return "-"
    return head + ("+dirty" if git("status", "--porcelain", "--untracked-files=no", "--", ".") else "")


def store(path, label, row, drop=()):
    """Set results[label] = row (and remove the labels in `drop`) in the json at `path`, under a lock,
    so that processes measuring parts of one run (--part) can share the file."""
    import fcntl

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path + ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        results = {}
        if os.path.exists(path):
            with open(path) as fh:
                results = json.load(fh)
        results[label] = row
        for name in drop:
            results.pop(name, None)
        tmp = f"{path}.{os.getpid()}.tmp"
        with open(tmp, "w") as fh:
            json.dump(results, fh, indent=1)
        os.replace(tmp, path)
    return results


def merge_parts(path, label) -> dict:
    """Join the rows 'LABEL, part i/n' of `path` (one run split over n processes by --part) into
    LABEL, the pairs in the whole run's order; the part rows are removed."""
    with open(path) as fh:
        results = json.load(fh)
    parts = {}
    for name, r in results.items():
        m = re.fullmatch(re.escape(label) + r", part (\d+)/(\d+)", name)
        if m:
            parts.setdefault(int(m.group(2)), {})[int(m.group(1))] = (name, r)
    complete = [n for n, got in parts.items() if sorted(got) == list(range(1, n + 1))]
    if not complete:
        sys.exit(f"no complete set of rows '{label}, part i/n' in {path}")
    n = max(complete)
    rows = [parts[n][i][1] for i in range(1, n + 1)]
    if not all(r.get("finished") for r in rows):
        sys.exit(f"a part of '{label}' has not finished (resume it with --part I/{n} --resume)")
    total = sum(len(r["per_pair"]) for r in rows)
    merged = [None] * total
    for i, r in enumerate(rows):
        merged[i::n] = r["per_pair"]
    row = dict(rows[0], command=rows[0]["command"].replace(f" --part 1/{n}", ""), per_pair=merged,
               started=min(r["started"] for r in rows), finished=max(r["finished"] for r in rows), merged_from=n)
    return store(path, label, row, drop=[parts[n][i][0] for i in range(1, n + 1)])


def distortions(mesh_a, mesh_b, p2p_ab, sources=(16, 48)) -> dict:
    """The map's geodesic distortion (matching.anchors.distortion_of: graph distances from the
    farthest points of A and their images), each shape scaled to unit area, per number of sources."""
    from fmatch_cli.geometry.graphs import edge_graph
    from fmatch_cli.matching.anchors import distortion_of

    def graph(m):
        v, f = _orig_verts(m), m.kept[m.faces]
        area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()
        v = v / np.sqrt(area)
        return v, edge_graph(v, f)

    (X_a, G_a), (_, G_b) = graph(mesh_a), graph(mesh_b)
    return {f"distortion_{s}": round(distortion_of(X_a, G_a, G_b, s)(np.asarray(p2p_ab)), 5) for s in sources}


def measure(args, pairs, row, out_path):
    import torch

    from fmatch_cli.evaluate import GeodesicDistances, geodesic_errors
    from fmatch_cli.io.mesh import load_mesh
    from fmatch_cli.matching import Matcher

    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    cache = args.cache_dir or tempfile.mkdtemp(prefix="fmatch-cal-cache-")
    kw = dict(settings=settings_of(args.set)) if args.set else {}
    matcher = Matcher("auto", tta=args.tta if args.tta == "auto" else int(args.tta), cache_dir=cache, **kw)
    work = tempfile.mkdtemp(prefix="fmatch-cal-")
    geo = {}
    for n, pair in enumerate(pairs):
        a_path, remade_v, sha = remake(pair, work, args.seed)
        gt_a, gt_b, gt_sym, offset = truth(pair, remade_v)
        t = time.perf_counter()
        res = matcher.match(a_path, pair["b"])
        wall = time.perf_counter() - t
        if pair["b"] not in geo:
            mb = load_mesh(pair["b"])
            geo[pair["b"]] = GeodesicDistances(_orig_verts(mb), mb.kept[mb.faces])
        err = float(geodesic_errors(None, None, res.p2p_ab, gt_a, gt_b, geo=geo[pair["b"]]).mean() * 100)
        rec = dict(group=pair["group"], kind=pair["kind"], a=os.path.basename(a_path), b=os.path.basename(pair["b"]),
                   model=res.info.get("model"), confidence=float(res.info["confidence"]), error=err,
                   residuals=res.info.get("residuals"),
                   seconds=round(float(res.seconds["total"]), 3), tta_stop=res.info.get("tta_stop"),
                   tta_steps=res.info.get("tta_steps", 0), wall_seconds=round(wall, 3), n_a=int(len(res.p2p_ab)),
                   gt_offset=round(offset, 3), file_sha1=sha,
                   stages={k: round(float(s), 3) for k, s in res.seconds.items() if k != "total"})
        rec.update(distortions(load_mesh(a_path), load_mesh(pair["b"]), res.p2p_ab))
        if gt_sym is not None:
            rec["error_sym"] = float(geodesic_errors(None, None, res.p2p_ab, gt_a, gt_sym, geo=geo[pair["b"]]).mean()
                                     * 100)
        row["per_pair"].append(rec)
        store(out_path, args.label, row)
        sym = f", sym {rec['error_sym']:.2f}" if "error_sym" in rec else ""
        print(f"  [{args.label}] {n + 1}/{len(pairs)} {pair['group']} {rec['a']} -> {rec['b']}: {err:.2f}{sym} "
              f"conf {rec['confidence']:.3f} {rec['model']} {rec['tta_stop']} ({rec['seconds']:.1f} s)", flush=True)
    row["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
    return store(out_path, args.label, row)


# ----------------------------------------------------------------------------- tables


def calibrated(rows) -> list:
    """The pairs the calibration is read on: every group but flip (its ground truth is ambiguous)."""
    return [r for r in rows if r["group"] != "flip"]


def calibration_table(rows) -> list:
    lines = ["| confidence | pairs | error < 5 | mean error | max error |", "|---|---|---|---|---|"]
    for lo, hi in BINS:
        sel = [r["error"] for r in rows if lo <= r["confidence"] < hi or (hi == 1.0 and r["confidence"] >= hi)]
        closed = "]" if hi == 1.0 else ")"
        if sel:
            lines.append(f"| [{lo}, {hi}{closed} | {len(sel)} | {np.mean(np.array(sel) < GOOD):.0%} | "
                         f"{np.mean(sel):.2f} | {max(sel):.2f} |")
        else:
            lines.append(f"| [{lo}, {hi}{closed} | 0 | - | - | - |")
    return lines


def rule_checks(rows) -> list:
    high = [r for r in rows if r["confidence"] >= 0.8]
    share = np.mean([r["error"] < GOOD for r in high]) if high else float("nan")
    bad = [r for r in rows if r["error"] > BAD and r["confidence"] >= 0.5]
    ok1 = "PASS" if high and share >= 0.95 else "FAIL"
    ok2 = "PASS" if not bad else "FAIL"
    return [f"- maps at confidence >= 0.8 with error < {GOOD:g}: {sum(r['error'] < GOOD for r in high)}/{len(high)}"
            f" = {share:.1%} (rule: >= 95%): {ok1}",
            f"- maps with error > {BAD:g} at confidence >= 0.5: {len(bad)} (rule: 0): {ok2}"]


def group_key(r) -> str:
    return f"{r['kind']} {r['group']}"


def group_table(rows) -> list:
    lines = ["| group | pairs | mean error | mean confidence | median s | max s | models | TTA stop |",
             "|---|---|---|---|---|---|---|---|"]
    groups = collections.defaultdict(list)
    for r in rows:
        groups[group_key(r)].append(r)
    for key, rs in groups.items():
        err = f"{np.mean([r['error'] for r in rs]):.2f}"
        if all("error_sym" in r for r in rs):
            err += f" (sym {np.mean([r['error_sym'] for r in rs]):.2f})"
        secs = [r["seconds"] for r in rs]
        models = ", ".join(f"{m} {c}" for m, c in sorted(collections.Counter(r["model"] for r in rs).items()))
        stops = ", ".join(f"{m} {c}" for m, c in sorted(collections.Counter(str(r["tta_stop"]) for r in rs).items()))
        lines.append(f"| {key} | {len(rs)} | {err} | {np.mean([r['confidence'] for r in rs]):.3f} | "
                     f"{np.median(secs):.1f} | {max(secs):.1f} | {models} | {stops} |")
    secs = [r["seconds"] for r in rows]
    lines.append(f"| all | {len(rows)} | {np.mean([r['error'] for r in rows]):.2f} | "
                 f"{np.mean([r['confidence'] for r in rows]):.3f} | {np.median(secs):.1f} | {max(secs):.1f} | | |")
    return lines


def odd_pairs(rows) -> list:
    """Pairs at confidence >= 0.5 with error >= 5 (flip pairs left out)."""
    odd = sorted((r for r in calibrated(rows) if r["confidence"] >= 0.5 and r["error"] >= GOOD),
                 key=lambda r: -r["error"])
    return [f"- {group_key(r)} {r['a']} -> {r['b']}: error {r['error']:.2f} at confidence {r['confidence']:.3f} "
            f"({r['model']}, {r['tta_stop']}, {r['seconds']:.1f} s)" for r in odd]


def comparison(results) -> list:
    labels = list(results)
    lines = ["| group | " + " | ".join(f"{lb} error | {lb} median s" for lb in labels) + " |",
             "|---|" + "---|---|" * len(labels)]
    keys = list(dict.fromkeys(group_key(r) for lb in labels for r in results[lb]["per_pair"]))
    for key in keys:
        cells = []
        for lb in labels:
            rs = [r for r in results[lb]["per_pair"] if group_key(r) == key]
            cells += [f"{np.mean([r['error'] for r in rs]):.2f}", f"{np.median([r['seconds'] for r in rs]):.1f}"] \
                if rs else ["-", "-"]
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    return lines


def markdown(results, only=None) -> str:
    out = []
    for label, row in results.items():
        if only and label != only:
            continue
        rows = row["per_pair"]
        if not rows:
            continue
        cal = calibrated(rows)
        secs = [r["seconds"] for r in rows]
        out += [f"### {label}", "", f"    {row['command']}", "",
                f"Code {row['code']}, {row['cpu']}, settings {row['settings'] or 'default'}; "
                f"{len(rows)} pairs, seconds per pair median {np.median(secs):.1f}, max {max(secs):.1f}.", "",
                f"Calibration ({len(cal)} pairs: every group but flip):", ""]
        out += calibration_table(cal) + [""] + rule_checks(cal) + [""]
        out += ["Per group (flip: error against the ground truth, sym: against the symmetric one):", ""]
        out += group_table(rows) + [""]
        routing = collections.Counter(f"{r['kind']} -> {r['model']}" for r in rows)
        out += ["Routing: " + ", ".join(f"{k} {v}" for k, v in sorted(routing.items())), ""]
        odd = odd_pairs(rows)
        none = ["No pair at confidence >= 0.5 has error >= 5."]
        out += ["Confidence >= 0.5 with error >= 5:", ""] + odd if odd else none
        out += [""]
    if only is None and sum(bool(r["per_pair"]) for r in results.values()) > 1:
        out += ["### side by side", ""] + comparison({k: v for k, v in results.items() if v["per_pair"]}) + [""]
    return "\n".join(out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--kinds", default="faust,smal")
    ap.add_argument("--per-kind", type=int, default=8)
    ap.add_argument("--ways", default=",".join(WAYS), help=f"groups to measure, of {', '.join(WAYS)}")
    ap.add_argument("--flips", type=int, default=10, help="FAUST_r pairs of the flip group")
    ap.add_argument("--src", default=SRC, help="the src folder whose fmatch_cli is measured [default: this repo's]")
    ap.add_argument("--label", default="after", help="the results key")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a setting that differs from its default, as fmatch match --set (repeatable)")
    ap.add_argument("--tta", default="auto", help="auto (the default rule) or a fixed number of steps of tta.scope")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resume", action="store_true", help="keep --label's pairs already in --out, match the rest")
    ap.add_argument("--max-pairs", type=int, default=10 ** 9, help="an evenly spaced subset, for a quick check")
    ap.add_argument("--cache-dir", default=None, help="spectral cache [default: a new empty folder]")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "calibration.json"))
    ap.add_argument("--markdown-only", action="store_true", help="print the tables of --out; nothing is measured")
    ap.add_argument("--part", default=None, metavar="I/N",
                    help="match every N-th pair from the I-th, as the row 'LABEL, part I/N' (see --merge-parts)")
    ap.add_argument("--merge-parts", action="store_true",
                    help="join --label's rows of a run split by --part into one row; nothing is measured")
    args = ap.parse_args()
    if args.markdown_only:
        with open(args.out) as fh:
            results = json.load(fh)
        only = args.label if "--label" in sys.argv[1:] else None
        print(markdown(results, only))
        return
    if args.merge_parts:
        print(markdown(merge_parts(args.out, args.label), args.label))
        return
    if not os.path.isdir(args.data):
        sys.exit(f"benchmark data not found at {args.data}: set FMATCH_DATA or --data")
    kinds = [k for k in args.kinds.split(",") if k]
    ways = [w for w in args.ways.split(",") if w]
    unknown = [k for k in kinds if k not in ("faust", "smal")] + [w for w in ways if w not in WAYS]
    if unknown:
        sys.exit(f"unknown kind or way: {', '.join(unknown)} (kinds faust, smal; ways {', '.join(WAYS)})")
    pairs = subset(build_pairs(args.data, kinds, args.per_kind, ways, args.flips), args.max_pairs)
    if args.part:
        i, n = (int(x) for x in args.part.split("/"))
        if not 1 <= i <= n:
            sys.exit(f"--part {args.part}: expected I/N with 1 <= I <= N")
        pairs, args.label = pairs[i - 1::n], f"{args.label}, part {i}/{n}"
    argv = sys.argv[1:]
    if "--cache-dir" in argv:
        i = argv.index("--cache-dir")
        argv = argv[:i] + argv[i + 2:]
    argv = [a for a in argv if a != "--resume"]
    if "--src" in argv:  # no machine's paths in the record
        argv[argv.index("--src") + 1] = "SRC"
    row = dict(command="python bench/calibration.py " + " ".join(argv), code=code_of(SRC), cpu=cpu_name(),
               settings=args.set, started=time.strftime("%Y-%m-%d %H:%M:%S"), per_pair=[])
    if args.resume and os.path.exists(args.out):
        with open(args.out) as fh:
            row = json.load(fh).get(args.label, row)
        done = {(r["group"], r["a"], r["b"]) for r in row["per_pair"]}
        pairs = [p for p in pairs if (p["group"], a_name(p), os.path.basename(p["b"])) not in done]
    print(f"{len(pairs)} pairs to match, fmatch_cli from {os.path.dirname(fmatch_cli.__file__)} ({row['code']})",
          flush=True)
    results = measure(args, pairs, row, args.out)
    print(markdown(results, args.label))


if __name__ == "__main__":
    main()
