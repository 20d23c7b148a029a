"""Which starting maps the training-free path should solve (docs/axiomatic.md).

For every pair of a validation file (training shapes only), each start of a grid (two energies
x four sizes k0, axiomatic.Start) is solved, refined by ZoomOut both ways to 200, and its
nearest-neighbour map's residuals, confidence and mean geodesic error x100 are recorded. The tables then give, for families of starts, the error of the start that
axiomatic.start_score picks (as match_shapes does) or the confidence picks, and the seconds the
family costs per pair.

    python experiments/zoomout_starts.py bench/val_pairs/faust_zoomout.txt bench/val_pairs/faust_zoomout_check.txt
    python experiments/zoomout_starts.py --part 1/2 ...   # every 2nd pair from the 1st; --table joins the parts

Results: experiments/results/zoomout_starts.json ({file: {pair: {start: error, confidence, residuals, seconds}}}).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
BENCH = os.path.join(HERE, "..", "bench")  # bench/accuracy.py's helpers, bench/val_pairs
sys.path.insert(0, os.path.join(HERE, "..", "src"))
sys.path.insert(0, BENCH)
sys.path.insert(0, HERE)

from accuracy import _orig_verts, val_pairs  # noqa: E402

from fmatch_cli.fmaps import axiomatic as ax  # noqa: E402

ENERGIES = {"D1W1": {}, "D1W2": dict(weights=ax.WIDE["weights"]),
            "D2W1": dict(n_eig=ax.WIDE["n_eig"], step=ax.WIDE["step"]), "D2W2": ax.WIDE}
SIZES = (20, 25, 30, 35)
GRID = {f"{e}k{k}": ax.Start(k, **kw) for e, kw in ENERGIES.items() for k in SIZES}
FAMILIES = {
    "D1W1 k20,25,30 (before)": ["D1W1k20", "D1W1k25", "D1W1k30"],
    "D1W1 k20-35": [f"D1W1k{k}" for k in SIZES],
    "D1W1 + D2W2, k20-35": [f"{e}k{k}" for e in ("D1W1", "D2W2") for k in SIZES],
    "all four energies, k20,30": [f"{e}k{k}" for e in ENERGIES for k in (20, 30)],
    "all four energies, k25,35": [f"{e}k{k}" for e in ENERGIES for k in (25, 35)],
    "D1W1 + D1W2, k20-35": [f"{e}k{k}" for e in ("D1W1", "D1W2") for k in SIZES],
    "all four energies, k30": [f"{e}k30" for e in ENERGIES],
    "all 16": list(GRID),
}


NAMES = {spec: name for name, spec in GRID.items()}
# the shipped rule: axiomatic.STARTS in order, stopping at axiomatic.STOP_SCORE from the
# axiomatic.MIN_STARTS-th start on; the table also tries the other thresholds of STOPS
SHIPPED = [NAMES[s] for s in ax.STARTS]
STOPS = (9.0, 9.2, ax.STOP_SCORE, 9.6)


def kept(row, names, key, stop=None, min_starts=ax.MIN_STARTS):
    """(error of the start kept, starts tried) as match_shapes keeps one, stopping early at stop."""
    best, n = None, 0
    for n, c in enumerate(names, 1):
        if best is None or key(row[c]) < best[0]:
            best = (key(row[c]), row[c]["err"])
        if stop is not None and n >= min_starts and ax.start_score(row[c]["resid"]) >= stop:
            break
    return best[1], n


def measure(pair, cache):
    from fmatch_cli.fmaps import confidence
    from fmatch_cli.evaluate import GeodesicDistances, geodesic_errors
    from fmatch_cli.io.map_files import read_vertex_list
    from fmatch_cli.spectral.preprocess import load_shape

    a, b, ga, gb = pair
    ma, sa, _ = load_shape(a, 200, cache)
    mb, sb, _ = load_shape(b, 200, cache)
    if ma.n_vertices != ma.n_original or mb.n_vertices != mb.n_original:
        raise SystemExit(f"{a} or {b}: the loader removed vertices; this benchmark needs meshes it keeps whole")
    geo = GeodesicDistances(_orig_verts(mb), mb.kept[mb.faces])
    gta, gtb = read_vertex_list(ga), read_vertex_list(gb)
    da, db = ax.spectral_data(sa), ax.spectral_data(sb)
    sub_a, sub_b = ax.farthest_points(sa.vertices, ax.SAMPLES), ax.farthest_points(sb.vertices, ax.SAMPLES)
    row = {}
    for name, spec in GRID.items():
        t = time.perf_counter()
        C0, _ = ax.solve_start(da, db, spec)
        _, p_ab, p_ba = ax.refine(C0, da, db, sub_a, sub_b, ax.K_FINAL, ax.ZOOM_STEP)
        resid = confidence.shape_residuals(sa, sb, p_ab, p_ba)
        conf = confidence.score(resid)
        err = float(geodesic_errors(None, None, p_ab, gta, gtb, geo=geo).mean() * 100)
        row[name] = dict(err=err, conf=conf, resid=resid, sec=time.perf_counter() - t)
    return row


def pick_key(pick):
    """(row -> sort key, lowest first) for the way a start is picked: 'score' (axiomatic.start_score,
    as shipped) or 'confidence' (the confidence's own model)."""
    if pick == "score":
        return lambda r: -ax.start_score(r["resid"])
    return lambda r: -r["conf"]


def table(results, files, pick="score"):
    key = pick_key(pick)
    lines = ["| starts | n | " + " | ".join(os.path.basename(f) for f in files)
             + " | all | one person | two | > 5 | starts tried | s / pair (mean) |",
             "|---|---|" + "---|" * (len(files) + 6)]
    fams = [(n, names, None) for n, names in FAMILIES.items()]
    if pick == "score":
        fams += [(f"all 16 in STARTS order, stop at score {t} from start {ax.MIN_STARTS}"
                  + (" (shipped)" if t == ax.STOP_SCORE else ""), SHIPPED, t) for t in STOPS]
    for fam, names, stop in fams:
        cells, every = [], []
        for f in files:
            rows = results.get(os.path.basename(f), {})
            out = [kept(r, names, key, stop) for r in rows.values()]
            cells.append(f"{np.mean([e for e, _ in out]):.2f}" if out else "-")
            every += [(k, e, sum(r[c]["sec"] for c in names[:m]), m) for (k, r), (e, m) in zip(rows.items(), out)]
        e = np.array([x[1] for x in every])
        one = np.array([int(k.split()[0][-3:]) // 10 == int(k.split()[1][-3:]) // 10 for k, *_ in every])
        lines.append(f"| {fam} | {len(names)} | " + " | ".join(cells) + f" | {e.mean():.2f} | {e[one].mean():.2f} | "
                     f"{e[~one].mean():.2f} | {(e > 5).sum()} | {np.mean([x[3] for x in every]):.1f} | "
                     f"{np.mean([x[2] for x in every]):.1f} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("pairs", nargs="+", help="pairs files of training shapes (bench/val_pairs/*.txt)")
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--part", default="1/1", help="I/N: every N-th pair from the I-th")
    ap.add_argument("--table", action="store_true", help="print the table of the stored results only")
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--pick", default="score,confidence", help="how a family's start is picked: score, confidence or both")
    args = ap.parse_args()
    if not os.path.isdir(args.data):
        sys.exit(f"benchmark data not found at {args.data}: set FMATCH_DATA or --data")
    import torch

    from fmatch_cli.spectral.cache import default_cache_dir

    torch.set_num_threads(1)
    path = os.path.join(HERE, "results", "zoomout_starts.json")
    load = lambda: json.load(open(path)) if os.path.exists(path) else {}
    if not args.table:
        i, n = (int(x) for x in args.part.split("/"))
        for f in args.pairs:
            key = os.path.basename(f)
            for pair in val_pairs(args.data, f)[i - 1::n]:
                row = measure(pair, args.cache_dir or default_cache_dir())
                name = os.path.basename(pair[0])[:-4] + " " + os.path.basename(pair[1])[:-4]
                print(name, " ".join(f"{c}:{r['err']:.1f}/{r['conf']:.2f}" for c, r in row.items()), flush=True)
                results = load()  # other parts write beside this one
                results.setdefault(key, {})[name] = row
                tmp = f"{path}.{os.getpid()}.tmp"
                with open(tmp, "w") as fh:
                    json.dump(results, fh, indent=1)
                os.replace(tmp, path)
    for pick in args.pick.split(","):
        print(f"\npicked by {pick}:\n" + table(load(), args.pairs, pick))


if __name__ == "__main__":
    main()
