"""Accuracy benchmark: mean geodesic error x100 (unit area, Dijkstra), AUC and seconds per pair.

    python bench/accuracy.py [--data DIR] [--datasets faust,smal,shrec] [--tta auto|N] [--tta-pairs 20]
    python bench/accuracy.py --val bench/val_pairs/faust_train.txt [--model faust] [--methods network,tta]

Every unordered pair (A, B) of test shapes is matched A -> B. Rows: the shipped model without
TTA (all pairs), with TTA (an evenly spaced subset of --tta-pairs pairs, all with 0), the
zoomout baseline, and the paper's published numbers (quoted, not measured). Results go to
bench/results/accuracy.json and the "Accuracy" section of BENCHMARKS.md is regenerated.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import re
import platform
import statistics
import sys
import time
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "src"))

from fmatch_cli.evaluate import GeodesicDistances, auc, geodesic_errors, pck_curve, raw_triangles  # noqa: E402
from fmatch_cli.io.map_files import baryc_to_vertices, read_baryc_gt, read_vertex_list  # noqa: E402
from fmatch_cli.matching import Matcher  # noqa: E402
from fmatch_cli.io.mesh import load_mesh  # noqa: E402

PAPER = {"faust": 1.5, "smal": 3.6, "shrec_cuts": 2.3, "shrec_holes": 6.9}
PAPER_ZOOMOUT = {"faust": 6.1, "smal": 38.4}
ZOOMOUT_ROW = "fmatch --method zoomout (no training)"


def dataset_pairs(data, name):
    """[(path_a, path_b, gt_a, gt_b)] with 0-based ground-truth vertex lists (gt on A, on B)."""
    out = []
    if name in ("faust", "smal"):
        root = os.path.join(data, "FAUST_r" if name == "faust" else "SMAL_r")
        if name == "faust":
            test = [f"tr_reg_{i:03d}" for i in range(80, 100)]
        else:
            with open(os.path.join(root, "test.txt")) as fh:
                test = [ln.strip() for ln in fh if ln.strip()]
        for i in range(len(test)):
            for j in range(i + 1, len(test)):
                a, b = test[i], test[j]
                out.append((os.path.join(root, "off", a + ".off"), os.path.join(root, "off", b + ".off"),
                            os.path.join(root, "corres", a + ".vts"), os.path.join(root, "corres", b + ".vts")))
    else:  # shrec_cuts / shrec_holes: partial -> full
        kind = name.split("_")[1]
        for p in sorted(glob.glob(os.path.join(data, "SHREC16", kind, "*.off"))):
            cls = os.path.basename(p).split("_")[1]
            out.append((p, os.path.join(data, "SHREC16", "null", cls + ".off"), p[:-4] + ".baryc_gt", None))
    return out


def remeshed_pairs(pairs, seed: int, folder: str) -> list:
    """pairs with each A replaced by a remeshed copy (train.remesh.remade: decimated, anisotropic,
    subdivided, denser on one side or noisy, 3k-20k vertices; one copy per shape, drawn from
    (seed, the shape's file name)), written as folder/<stem>_remeshed.off with its ground truth:
    for each template point the copy's vertex nearest to the original vertex (cKDTree)."""
    import zlib

    import trimesh
    from scipy.spatial import cKDTree

    from fmatch_cli.io.map_files import read_vertex_list
    from fmatch_cli.train.remesh import remade

    os.makedirs(folder, exist_ok=True)
    made, out = {}, []
    for a, b, ga, gb in pairs:
        if a not in made:
            mesh = trimesh.load(a, process=False)
            v, f = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces)
            rng = np.random.default_rng([seed, zlib.crc32(os.path.basename(a).encode())])
            v2, f2, way = remade(v, f, rng)
            path = os.path.join(folder, os.path.splitext(os.path.basename(a))[0] + "_remeshed.off")
            trimesh.Trimesh(v2, f2, process=False).export(path)
            gt = cKDTree(v2).query(v[read_vertex_list(ga)])[1]
            gt_path = path[:-4] + ".txt"
            np.savetxt(gt_path, gt, fmt="%d")  # 0-based
            made[a] = (path, gt_path, way, len(v2))
        out.append((made[a][0], b, made[a][1], gb))
    for a, (path, _, way, n) in made.items():
        print(f"  {os.path.basename(a)} -> {os.path.basename(path)}: {way}, {n} vertices", flush=True)
    return out


def val_pairs(data, path):
    """[(path_a, path_b, gt_a, gt_b)] of a pairs file of shape names (bench/val_pairs/*.txt), looked
    up in FAUST_r or SMAL_r by the file name's first word."""
    from fmatch_cli.io.map_files import read_pairs

    root = os.path.join(data, "SMAL_r" if os.path.basename(path).startswith("smal") else "FAUST_r")
    names = read_pairs(path)
    return [(os.path.join(root, "off", a + ".off"), os.path.join(root, "off", b + ".off"),
             os.path.join(root, "corres", a + ".vts"), os.path.join(root, "corres", b + ".vts")) for a, b in names]


def ground_truth(mesh_a, path_b, gt_a, gt_b):
    if gt_b is None:  # .baryc_gt: every vertex of partial A -> the heaviest corner on full B
        face, w = read_baryc_gt(gt_a, mesh_a.n_original)
        return np.arange(mesh_a.n_original), baryc_to_vertices(raw_triangles(path_b), face, w)
    return read_vertex_list(gt_a), read_vertex_list(gt_b)


def run(matcher, pairs, label, progress=True):
    """Match every pair; the row: mean error, AUC, median seconds, per-pair errors, TTA steps,
    and each pair's confidence and residuals with their Spearman rank correlation to the error."""
    geo, errs, secs, per_pair, steps, scopes, first, conf, resid, chosen = {}, [], [], [], [], [], [], [], [], []
    distortions, kept, matched = [], [], []  # matched: the pipeline's seconds after the spectral stage
    for n, (a, b, ga, gb) in enumerate(pairs):
        t = time.perf_counter()
        res = matcher.match(a, b)
        secs.append(time.perf_counter() - t)
        matched.append(res.seconds["total"] - res.seconds.get("load", 0.0))
        steps.append(res.info.get("tta_steps", 0))
        scopes.append(res.info.get("tta_scope") or "-")
        first.append(res.info.get("tta_loss_first"))
        chosen.append(res.info.get("model", "-"))
        distortions.append([res.info[k] for k in ("tta_distortion_first", "tta_distortion")]
                           if "tta_distortion" in res.info else None)
        kept.append(res.info.get("tta_kept", "adapted" if res.info.get("tta_steps") else None))
        gta, gtb = ground_truth(load_mesh(a), b, ga, gb)
        if b not in geo:
            mb = load_mesh(b)
            geo[b] = GeodesicDistances(_orig_verts(mb), mb.kept[mb.faces])
        e = geodesic_errors(None, None, res.p2p_ab, gta, gtb, geo=geo[b])
        errs.append(e)
        per_pair.append(float(e.mean() * 100))
        conf.append(res.info["confidence"])
        resid.append(res.info["residuals"])
        if progress:
            print(f"  [{label}] {n + 1}/{len(pairs)} {os.path.basename(a)} -> {os.path.basename(b)}: "
                  f"{per_pair[-1]:.2f} ({secs[-1]:.1f} s, TTA {steps[-1]} {scopes[-1]}, "
                  f"confidence {conf[-1]:.2f})", flush=True)
    allerr = np.concatenate(errs)
    th, pck = pck_curve(allerr)
    return dict(pairs=len(pairs), error=float(np.mean(per_pair)), auc=float(auc(th, pck)), cpu=cpu_name(),
                median_seconds=float(statistics.median(secs)), mean_seconds=float(np.mean(secs)),
                mean_tta_steps=float(np.mean(steps)), tta_scopes={s: scopes.count(s) for s in set(scopes)},
                models={m: chosen.count(m) for m in set(chosen)},
                per_pair=per_pair, per_pair_tta_steps=steps, per_pair_tta_loss_first=first,
                per_pair_tta_distortions=distortions, per_pair_tta_kept=kept,
                seconds=[round(s, 3) for s in secs], match_seconds=[round(s, 3) for s in matched],
                confidence=conf, residuals=resid, spearman=spearman(conf, per_pair))


def spearman(x, y) -> float | None:
    """Spearman rank correlation of two lists (None under 3 values or when one is constant)."""
    from scipy.stats import spearmanr

    if len(x) < 3 or len(set(x)) < 2 or len(set(y)) < 2:
        return None
    return float(spearmanr(x, y).statistic)


def _orig_verts(mesh):
    """Vertices in the user's original numbering (unreferenced ones left at their nearest kept)."""
    v = np.zeros((mesh.n_original, 3))
    v[:] = mesh.vertices[mesh.to_cleaned]
    v[mesh.kept] = mesh.vertices
    return v


def subset(pairs, m):
    if m >= len(pairs):
        return pairs
    idx = np.linspace(0, len(pairs) - 1, m).round().astype(int)
    return [pairs[i] for i in idx]


def git_commit() -> str | None:
    """The repository's HEAD commit (short), recorded with each measured row; None outside a clone."""
    import subprocess

    try:
        out = subprocess.run(["git", "-C", HERE, "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    except OSError:
        return None
    return out.stdout.strip() or None


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo where there is one, with the architecture."""
    try:
        with open("/proc/cpuinfo") as fh:
            for ln in fh:
                if ln.startswith("model name"):
                    return f"{ln.split(':', 1)[1].strip()} ({platform.machine()})"
    except OSError:
        pass
    return platform.processor() or platform.machine()


def write_markdown(results):
    lines = ["## Accuracy", "",
             "Mean geodesic error x100 (unit area, Dijkstra on the edge graph), PCK AUC (thresholds 0-0.1),",
             "median wall seconds per pair (preprocessing cached). Measured by:", ""]
    measured = [r["command"] for rows in results.values() for r in rows.values() if "quoted" not in r]
    lines += [f"    {c}" for c in dict.fromkeys(measured)]
    lines += ["",
             "Seconds are wall time with one torch thread on the row's CPU, often a machine shared with",
             "other jobs: compare them within one CPU only. Each row measured the code of the commit named",
             "in its last column.", "",
             "The Spearman column is the rank correlation between each pair's confidence and its error",
             "(negative: lower confidence, larger error; docs/confidence.md).", "",
             "| dataset | method | pairs | error x100 | AUC | s / pair | Spearman | CPU | commit |",
             "|---|---|---|---|---|---|---|---|---|"]
    for ds, rows in results.items():
        for method, r in sorted(rows.items(), key=lambda kv: "quoted" in kv[1]):  # measured rows first
            if "quoted" in r:
                lines.append(f"| {ds} | {method} | - | {r['quoted']} (quoted, not measured) | - | - | - | - | - |")
            else:
                sp = "-" if r.get("spearman") is None else f"{r['spearman']:.2f}"
                lines.append(f"| {ds} | {method} | {r['pairs']} | {r['error']:.2f} | {r['auc']:.3f} | "
                             f"{r['median_seconds']:.2f} | {sp} | {r.get('cpu', '-')} | {r.get('commit') or '-'} |")
    return "\n".join(lines) + "\n"


def replace_section(path, title, text):
    old = open(path).read() if os.path.exists(path) else "# Benchmarks\n"
    start = old.find(f"## {title}")
    if start < 0:
        new = old.rstrip("\n") + "\n\n" + text
    else:
        end = old.find("\n## ", start + 1)
        new = old[:start] + text + ("" if end < 0 else old[end:])
    with open(path + ".tmp", "w") as fh:
        fh.write(new)
    os.replace(path + ".tmp", path)


def merge_parts(results) -> dict:
    """{dataset: {row: merged row}} for every complete set of rows 'LABEL, part i/n' (the rows of
    one run split over n processes): per-pair lists in the whole run's order, the mean error and
    median seconds recomputed, the AUC as the pair-weighted mean of the parts' (exact where every
    pair has as many ground-truth points, as in FAUST_r and SMAL_r)."""
    out = {}
    for ds, rows in results.items():
        groups = {}
        for name, r in rows.items():
            m = re.fullmatch(r"(.*), part (\d+)/(\d+)", name)
            if m:
                groups.setdefault((m.group(1), int(m.group(3))), {})[int(m.group(2))] = r
        for (label, n), parts in groups.items():
            if sorted(parts) != list(range(1, n + 1)):
                continue
            total = sum(p["pairs"] for p in parts.values())
            row = dict(parts[1], pairs=total, command=parts[1]["command"].replace(f" --zoomout-part 1/{n}", "")
                       .replace(f" --tta-part 1/{n}", "").replace(f" --network-part 1/{n}", ""))
            for key in ("per_pair", "per_pair_tta_steps", "per_pair_tta_loss_first", "per_pair_tta_distortions",
                        "per_pair_tta_kept", "seconds", "match_seconds", "confidence", "residuals"):
                if key in row:
                    row[key] = [None] * total
                    for i, p in parts.items():
                        row[key][i - 1::n] = p[key]
            for key in ("models", "tta_scopes"):  # counts of pairs
                if key in row:
                    row[key] = {}
                    for p in parts.values():
                        for name, count in p[key].items():
                            row[key][name] = row[key].get(name, 0) + count
            if "per_pair_tta_steps" in row:
                row["mean_tta_steps"] = float(np.mean(row["per_pair_tta_steps"]))
            row["error"] = float(np.mean(row["per_pair"]))
            row["auc"] = float(sum(p["auc"] * p["pairs"] for p in parts.values()) / total)
            row["median_seconds"] = float(statistics.median(row["seconds"]))
            row["mean_seconds"] = float(np.mean(row["seconds"]))
            row["spearman"] = spearman(row["confidence"], row["per_pair"])
            row["merged_from"] = n
            out.setdefault(ds, {})[label] = row
    return out


def part_of(pairs, label, spec):
    """(every N-th pair from the I-th, 'LABEL, part I/N') for spec 'I/N' (1-based), the rows
    merge_parts joins; (pairs, label) without a spec."""
    if not spec:
        return pairs, label
    i, n = (int(x) for x in spec.split("/"))
    return pairs[i - 1::n], f"{label}, part {i}/{n}"


def _store(res_path, ds, rows) -> dict:
    """Write the rows just measured for one dataset into accuracy.json as it is now (other runs
    may be going on beside this one), atomically; returns the whole file's results."""
    results = {}
    if os.path.exists(res_path):
        with open(res_path) as fh:
            results = json.load(fh)
    results.setdefault(ds, {}).update(rows)
    _write_json(res_path, results)
    return results


def _write_json(path, results) -> None:
    """results into path atomically (a temporary file renamed)."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as fh:
        json.dump(results, fh, indent=1)
    os.replace(tmp, path)


def settings_of(items):
    """settings.Settings with --set KEY=VALUE items applied (as fmatch match --set)."""
    from fmatch_cli.settings import DEFAULTS, parse_assignments, with_values

    return with_values(DEFAULTS, parse_assignments(items))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--datasets", default="faust,smal,shrec")
    ap.add_argument("--tta", default="auto", help="TTA row: 'auto' (the adaptive rule) or a fixed number of steps")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a setting that differs from its default, as fmatch match --set (repeatable; the rows "
                         "say which)")
    ap.add_argument("--val", default=None,
                    help="a pairs file of training shapes (bench/val_pairs/*.txt): measure its pairs (all of them) "
                         "instead of a dataset's test pairs, into bench/results/validation.json; BENCHMARKS.md "
                         "is left alone")
    ap.add_argument("--tta-pairs", type=int, default=20)
    ap.add_argument("--max-pairs", type=int, default=10 ** 9, help="evenly spaced subset for quick runs")
    ap.add_argument("--zoomout-pairs", type=int, default=10 ** 9)
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--no-markdown", action="store_true")
    ap.add_argument("--markdown-only", action="store_true",
                    help="rewrite the Accuracy section of BENCHMARKS.md from accuracy.json; nothing is measured "
                         "(no data needed)")
    ap.add_argument("--model", default=None,
                    help="shipped model name or checkpoint for every dataset [default: smal for SMAL_r when "
                         "installed, else faust]")
    ap.add_argument("--tta-part", default=None,
                    help="I/N: the TTA row measures every N-th pair of its sample from the I-th (1-based), "
                         "stored as its own row, so N processes can share a long TTA run")
    ap.add_argument("--network-part", default=None,
                    help="I/N: the no-TTA row measures every N-th pair from the I-th (1-based), stored as its own "
                         "row; --merge-parts joins the N rows into one")
    ap.add_argument("--zoomout-part", default=None,
                    help="I/N: the zoomout row measures every N-th of its pairs from the I-th (1-based), stored as "
                         "its own row; --merge-parts joins the N rows into one")
    ap.add_argument("--merge-parts", action="store_true",
                    help="replace each complete set of 'part i/n' rows of accuracy.json by their merged row")
    ap.add_argument("--remesh", type=int, default=None, metavar="SEED",
                    help="faust/smal: match a remeshed copy of each A (remeshed_pairs, seeded) to the original B; "
                         "rows go to DATASET_remeshed")
    ap.add_argument("--methods", default="network,tta,zoomout",
                    help="rows to (re)measure; other rows are kept from bench/results/accuracy.json")
    args = ap.parse_args()
    if args.merge_parts:
        res_path = os.path.join(HERE, "results", "accuracy.json")
        with open(res_path) as fh:
            results = json.load(fh)
        for ds, rows in merge_parts(results).items():
            for label, row in rows.items():
                for i in range(1, row["merged_from"] + 1):
                    results[ds].pop(f"{label}, part {i}/{row['merged_from']}", None)
                results[ds][label] = row
        _write_json(res_path, results)
        return
    if args.markdown_only:
        with open(os.path.join(HERE, "results", "accuracy.json")) as fh:
            results = json.load(fh)
        replace_section(os.path.join(HERE, "..", "BENCHMARKS.md"), "Accuracy", write_markdown(results))
        return
    args.tta = args.tta if args.tta == "auto" else int(args.tta)
    if not os.path.isdir(args.data):
        sys.exit(f"benchmark data not found at {args.data}: set FMATCH_DATA or --data")
    import torch

    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    from fmatch_cli.spectral.cache import default_cache_dir

    cache = args.cache_dir or default_cache_dir()
    methods = set(args.methods.split(","))
    argv = sys.argv[1:]  # the command each row records; the cache folder does not change a result
    if "--cache-dir" in argv:
        i = argv.index("--cache-dir")
        argv = argv[:i] + argv[i + 2:]
    cmd = "python bench/accuracy.py " + " ".join(argv)
    res_path = os.path.join(HERE, "results", "validation.json" if args.val else "accuracy.json")
    results = {}
    if os.path.exists(res_path):
        with open(res_path) as fh:
            results = json.load(fh)
    names = []
    for ds in args.datasets.split(","):
        names += ["shrec_cuts", "shrec_holes"] if ds == "shrec" else [ds]
    if args.val:
        names, args.tta_pairs, args.no_markdown = [os.path.splitext(os.path.basename(args.val))[0]], 10 ** 9, True
    commit = git_commit()
    for ds in names:  # each measured row records its command and the commit it ran at
        pairs = subset(val_pairs(args.data, args.val) if args.val else dataset_pairs(args.data, ds), args.max_pairs)
        if args.remesh is not None:
            if not ds.startswith(("faust", "smal")):
                sys.exit("--remesh: faust or smal only")
            pairs = remeshed_pairs(pairs, args.remesh, os.path.join(cache, f"remeshed-{args.remesh}"))
        model = args.model or ("smal" if ds.startswith("smal") and os.path.exists(
            os.path.join(HERE, "..", "src", "fmatch_cli", "models", "smal.pt")) else "faust")
        settings, suffix = settings_of(args.set), f" ({', '.join(args.set)})" if args.set else ""
        rows = {}  # the rows measured now; the others stay as accuracy.json has them when this one ends
        print(f"{ds}: {len(pairs)} pairs, model {model}", flush=True)
        if "network" in methods:
            sub, label = part_of(pairs, f"fmatch ({model} model), no TTA", args.network_part)
            rows[label + suffix] = dict(run(Matcher(model, tta=0, cache_dir=cache, settings=settings), sub, "no TTA"),
                                        command=cmd, commit=commit)
        if "tta" in methods and args.tta != 0 and args.tta_pairs > 0:
            sub, label = subset(pairs, args.tta_pairs), f"fmatch ({model} model), TTA {args.tta}"
            sub, label = part_of(sub, label + suffix, args.tta_part)
            rows[label] = dict(
                run(Matcher(model, tta=args.tta, cache_dir=cache, settings=settings), sub, "TTA"), command=cmd,
                commit=commit)
        if "zoomout" in methods and args.zoomout_pairs > 0:
            sub, label = subset(pairs, args.zoomout_pairs), ZOOMOUT_ROW
            sub, label = part_of(sub, label, args.zoomout_part)
            rows[label + suffix] = dict(run(Matcher(method="zoomout", cache_dir=cache, settings=settings), sub,
                                            "zoomout"), command=cmd, commit=commit)
        if ds in PAPER and not args.val and args.remesh is None:
            rows["paper (Cao et al. 3DV 2024)"] = {"quoted": PAPER[ds]}
        if ds in PAPER_ZOOMOUT and not args.val and args.remesh is None:
            rows["paper's ZoomOut"] = {"quoted": PAPER_ZOOMOUT[ds]}
        results = _store(res_path, ds + ("_remeshed" if args.remesh is not None else ""), rows)
    if not args.no_markdown:
        replace_section(os.path.join(HERE, "..", "BENCHMARKS.md"), "Accuracy", write_markdown(results))
    for ds, rows in results.items():
        for m, r in rows.items():
            print(ds, m, r.get("error", r.get("quoted")))


if __name__ == "__main__":
    main()
