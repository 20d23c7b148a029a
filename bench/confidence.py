"""How well `fmatch match`'s confidence ranks maps by their true error.

    python bench/confidence.py --split val  [--pairs 16]   # validation pairs of training shapes: fit
    python bench/confidence.py --split test [--pairs 0]    # test pairs: Spearman rows (0: all pairs)
    python bench/confidence.py --split test --markdown-only  # the section from confidence.json, nothing measured

Groups: FAUST_r with the FAUST model; SMAL_r with the FAUST model and with the SMAL model (good,
poor and wrong maps); each pair matched without TTA (--tta) by the shipped default otherwise.
--split val draws evenly spaced pairs of training shapes (FAUST_r tr_reg_000-079 mixing same
and different people; SMAL_r train.txt), stores each pair's residuals and error in
bench/results/confidence_val.json and fits the logistic model of confidence.py (printed, to be
copied there). --split test measures test pairs and writes the "Confidence" section of
BENCHMARKS.md from bench/results/confidence.json (one row per group).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "src"))

from accuracy import dataset_pairs, git_commit, replace_section, run, spearman, subset  # noqa: E402
from fmatch_cli.fmaps import confidence  # noqa: E402
from fmatch_cli.matching import Matcher  # noqa: E402
from fmatch_cli.settings import DEFAULTS  # noqa: E402

GROUPS = (("faust", "faust"), ("smal", "faust"), ("smal", "smal"))  # (dataset, model)


def training_pairs(data, ds):
    """All unordered pairs of training shapes as dataset_pairs gives test ones."""
    root = os.path.join(data, "FAUST_r" if ds == "faust" else "SMAL_r")
    if ds == "faust":
        names = [f"tr_reg_{i:03d}" for i in range(80)]
    else:
        with open(os.path.join(root, "train.txt")) as fh:
            names = [ln.strip() for ln in fh if ln.strip()]
    f = lambda sub, n, ext: os.path.join(root, sub, n + ext)
    return [(f("off", a, ".off"), f("off", b, ".off"), f("corres", a, ".vts"), f("corres", b, ".vts"))
            for i, a in enumerate(names) for b in names[i + 1:]]


def faust_mixed(pairs, m):
    """m FAUST_r pairs, half of one person (index // 10 alike), half of two, evenly spaced."""
    person = lambda p: int(os.path.basename(p)[7:10]) // 10
    same = [p for p in pairs if person(p[0]) == person(p[1])]
    other = [p for p in pairs if person(p[0]) != person(p[1])]
    return subset(same, m // 2) + subset(other, m - m // 2)


BAD_ERROR = 15.0  # a map this wrong must not be reported at 0.5 or more (docs/confidence.md)


OFFSET_MODELS = ("smal", "zoomout")  # the models with an offset of their own (confidence.score)


def fit(rows, l2: float = 1e-2, bad_weight: float = 1.0):
    """Logistic regression of 'error < GOOD_ERROR' on the residual features, weights kept <= 0, and
    an offset per model of OFFSET_MODELS (rows["model"]): (intercept, weights, offsets); see
    fit_logistic."""
    X = np.array([confidence.features(r) for r in rows["residuals"]])
    X = np.hstack([X, np.array([[m == o for o in OFFSET_MODELS] for m in rows["model"]], dtype=float)])
    n = len(confidence.NAMES)
    b, w = fit_logistic(X, np.array(rows["error"]), n, l2, bad_weight)
    return b, w[:n], dict(zip(OFFSET_MODELS, map(float, w[n:])))


def fit_logistic(X, err, bounded: int, l2: float = 1e-2, bad_weight: float = 1.0):
    """(intercept, weights (d,)) of the logistic regression of 'err < GOOD_ERROR' on X (m, d), the
    first `bounded` weights kept <= 0 (a larger residual never raises the confidence), the others
    free, with a small L2 penalty on the standardised weights. bad_weight: the weight of a map
    with error over BAD_ERROR against 1 for the others (a missed wrong map costs more than a
    warned good one)."""
    from scipy.optimize import minimize

    y = (err < DEFAULTS.confidence.good_error).astype(float)
    c = np.where(err > BAD_ERROR, bad_weight, 1.0)
    c = c / c.mean()
    mu, sd = X.mean(0), X.std(0) + 1e-12
    Z = (X - mu) / sd

    def loss(w):
        z = w[0] + Z @ w[1:]
        p = 1 / (1 + np.exp(-z))
        g = c * (p - y)
        return (c * (np.logaddexp(0, z) - y * z)).mean() + l2 * (w[1:] ** 2).sum(), \
            np.concatenate([[g.mean()], Z.T @ g / len(y) + 2 * l2 * w[1:]])

    bounds = [(None, None)] + [(None, 0.0)] * bounded + [(None, None)] * (X.shape[1] - bounded)
    w = minimize(loss, np.zeros(X.shape[1] + 1), jac=True, method="L-BFGS-B", bounds=bounds).x
    weights = w[1:] / sd
    return float(w[0] - (mu * weights).sum()), weights


def rule_counts(err, conf) -> str:
    """The calibration rules on maps (err, conf): >= 0.8 -> error < 5; error > BAD_ERROR never >= 0.5."""
    high, low = conf >= 0.8, conf < DEFAULTS.confidence.low
    good = err < DEFAULTS.confidence.good_error
    return (f"{len(err)} maps; at >= 0.8: {int(high.sum())}, error < 5 on {int((good & high).sum())}; "
            f"error > {BAD_ERROR:g} at >= 0.5: {int(((err > BAD_ERROR) & ~low).sum())}; "
            f"warned (< 0.5): good maps {int((low & good).sum())}, others {int((low & ~good).sum())}")


def report_fit(rows, bad_weight: float):
    """Fit on all rows and print the weights and the rules per source; then refit without each
    other-source group in turn and print the rules on the groups left out (held out)."""
    shipped = np.array([confidence.score(r, model=m) for r, m in zip(rows["residuals"], rows["model"])])
    print(f"the shipped weights (settings.ConfidenceSettings) on these maps: "
          f"{rule_counts(np.array(rows['error']), shipped)}")
    b, w, o = fit(rows, bad_weight=bad_weight)
    print("confidence.intercept =", round(b, 3))
    print("confidence.weights =", {n: round(float(x), 3) for n, x in zip(confidence.NAMES, w)})
    print("confidence.offsets =", {n: round(x, 3) for n, x in o.items()})
    conf = np.array([confidence.score(r, b, w, model=m, offsets=o) for r, m in zip(rows["residuals"], rows["model"])])
    err, group = np.array(rows["error"]), np.array(rows["group"])
    print("Spearman on the validation pairs with these weights:", spearman(list(conf), list(err)))
    source = np.array([g.split(" ")[0] for g in group])
    for name in sorted(set(source)):
        print(f"{name} (fitted on): {rule_counts(err[source == name], conf[source == name])}")
    print(f"all (fitted on): {rule_counts(err, conf)}")
    held = np.full(len(err), np.nan)
    for g in sorted(set(group[source == "other-source"])):
        out = group == g
        sub = {k: [v for v, x in zip(rows[k], out) if not x] for k in ("error", "residuals", "model")}
        bg, wg, og = fit(sub, bad_weight=bad_weight)
        held[out] = [confidence.score(r, bg, wg, model=m, offsets=og)
                     for r, m, x in zip(rows["residuals"], rows["model"], out) if x]
    sel = ~np.isnan(held)
    if sel.any():
        print(f"other-source, each group held out of the fit: {rule_counts(err[sel], held[sel])}")
    print(fit_table(group, err, conf, held))


def fit_table(group, err, conf, held) -> str:
    """Markdown: per validation group the maps, their mean error, the warned good and bad maps
    and those at >= 0.8 with the fitted weights (held out of the fit where `held` is a number)."""
    good, low = err < DEFAULTS.confidence.good_error, DEFAULTS.confidence.low
    lines = ["| validation group | maps | mean error | error < 5 | warned: good maps | warned: others | "
             ">= 0.8 (error < 5) | the same, group held out of the fit |", "|---|---|---|---|---|---|---|---|"]
    for g in list(dict.fromkeys(group)) + ["all"]:
        s = np.ones(len(err), bool) if g == "all" else group == g
        c, h, ok = conf[s], held[s], ~np.isnan(held[s])
        gh = good[s][ok]
        out = "-" if not ok.any() else \
            f"warned {int((h[ok][gh] < low).sum())} / {int(gh.sum())}, {int((h[ok] >= 0.8).sum())} " \
            f"({int(((h[ok] >= 0.8) & gh).sum())})"
        lines.append(f"| {g} | {int(s.sum())} | {err[s].mean():.2f} | {int(good[s].sum())} | "
                     f"{int((c[good[s]] < low).sum())} / {int(good[s].sum())} | "
                     f"{int((c[~good[s]] < low).sum())} / {int((~good[s]).sum())} | "
                     f"{int((c >= 0.8).sum())} ({int(((c >= 0.8) & good[s]).sum())}) | {out} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--split", choices=["val", "test"], required=True)
    ap.add_argument("--pairs", type=int, default=None, help="pairs per group, evenly spaced [val 16, test 0: all]")
    ap.add_argument("--tta", type=int, default=0)
    ap.add_argument("--groups", default=",".join(f"{d}:{m}" for d, m in GROUPS))
    ap.add_argument("--fit-only", action="store_true", help="val: refit from confidence_val.json")
    ap.add_argument("--calibration", default=None, metavar="JSON",
                    help="val: fit on the other-source pairs of bench/calibration.py too (but the flip group)")
    ap.add_argument("--calibration-label", default="trained",
                    help="val: the label of --calibration's rows (trained: the shipped models' trained weights' "
                         "maps, which decide whether a pair adapts; trained_stage4: those the weights were fitted on)")
    ap.add_argument("--bad-weight", type=float, default=1.0,
                    help="val: weight of a map with error over 15 in the fit (1: plain logistic regression)")
    ap.add_argument("--no-markdown", action="store_true")
    ap.add_argument("--markdown-only", action="store_true",
                    help="rewrite the Confidence section of BENCHMARKS.md from confidence.json; nothing is measured")
    args = ap.parse_args()
    if args.markdown_only:  # nothing is measured: no data needed
        with open(os.path.join(HERE, "results", "confidence.json")) as fh:
            replace_section(os.path.join(HERE, "..", "BENCHMARKS.md"), "Confidence", markdown(json.load(fh)))
        return
    if not os.path.isdir(args.data):
        sys.exit(f"benchmark data not found at {args.data}: set FMATCH_DATA or --data")
    import torch

    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    m = args.pairs if args.pairs is not None else (16 if args.split == "val" else 0)
    out = os.path.join(HERE, "results", "confidence_val.json" if args.split == "val" else "confidence.json")
    results = json.load(open(out)) if os.path.exists(out) else {}
    cmd = "python bench/confidence.py " + " ".join(sys.argv[1:])
    for group in ([] if args.fit_only else args.groups.split(",")):
        ds, model = group.split(":")
        method = "zoomout" if model == "zoomout" else "network"
        if args.split == "val":
            pairs = training_pairs(args.data, ds)
            pairs = faust_mixed(pairs, m) if ds == "faust" else subset(pairs, m)
        else:
            pairs = dataset_pairs(args.data, ds)
            pairs = subset(pairs, m) if m else pairs
        matcher = Matcher(method=method) if method == "zoomout" else Matcher(model, tta=args.tta)
        r = run(matcher, pairs, group)
        row = dict(dataset=ds, model=model, tta=args.tta, pairs=r["pairs"], error=r["per_pair"],
                   confidence=r["confidence"], residuals=r["residuals"], spearman=r["spearman"], command=cmd,
                   cpu=r["cpu"], commit=git_commit(),
                   per_residual={n: spearman([x[n] if x[n] is not None else np.nan for x in r["residuals"]],
                                             r["per_pair"]) for n in confidence.NAMES})
        results[group] = row
        os.makedirs(os.path.dirname(out), exist_ok=True)
        with open(out + ".tmp", "w") as fh:
            json.dump(results, fh, indent=1)
        os.replace(out + ".tmp", out)
        print(f"{group}: {r['pairs']} pairs, mean error {np.mean(r['per_pair']):.2f}, "
              f"Spearman(confidence, error) {r['spearman']}", flush=True)
    if args.split == "val":
        rows = {"error": [], "residuals": [], "group": [], "model": []}
        for name, g in results.items():
            rows["error"] += g["error"]
            rows["residuals"] += g["residuals"]
            rows["group"] += [f"training pairs {name}"] * len(g["error"])
            rows["model"] += [g["model"]] * len(g["error"])
        if args.calibration:
            with open(args.calibration) as fh:
                cal = [r for r in json.load(fh)[args.calibration_label]["per_pair"] if r["group"] != "flip"]
            rows["error"] += [r["error"] for r in cal]
            rows["residuals"] += [r["residuals"] for r in cal]
            rows["group"] += [f"other-source {r['kind']} {r['group']}" for r in cal]
            rows["model"] += [r["model"] for r in cal]
        report_fit(rows, args.bad_weight)
        return
    if not args.no_markdown:
        replace_section(os.path.join(HERE, "..", "BENCHMARKS.md"), "Confidence", markdown(results))


def markdown(results) -> str:
    lines = ["## Confidence", "",
             "Spearman rank correlation between `fmatch match`'s confidence and the pair's true mean geodesic",
             "error (negative: the lower the confidence, the worse the map), and how many pairs the warning",
             f"(confidence below {DEFAULTS.confidence.low}) flags among the good (error < {DEFAULTS.confidence.good_error}) and",
             "the bad maps. Each row is an evenly spaced subset of a test set's pairs (FAUST_r 190, SMAL_r",
             "136), matched by the network without TTA; the weights and threshold were fixed before, on",
             "validation pairs of training shapes (docs/confidence.md). The Accuracy table's Spearman column",
             "ranks the maps of its rows the same way, over all their pairs. Measured by:", ""]
    lines += [f"    {c}" for c in dict.fromkeys(r["command"] for r in results.values())]
    machines = dict.fromkeys(r.get("cpu", "CPU not recorded") + (f", commit {r['commit']}" if r.get("commit") else "")
                             for r in results.values())
    lines += ["", f"Machine: {'; '.join(machines)}.", "",
              "| dataset | model | TTA | pairs | mean error | Spearman | warned: good maps | warned: bad maps |",
              "|---|---|---|---|---|---|---|---|"]
    for r in results.values():
        err, conf = np.array(r["error"]), np.array(r["confidence"])
        good, warn = err < DEFAULTS.confidence.good_error, conf < DEFAULTS.confidence.low
        frac = lambda sel: f"{int((warn & sel).sum())} / {int(sel.sum())}"
        sp = "-" if r["spearman"] is None else f"{r['spearman']:.2f}"
        lines.append(f"| {r['dataset']} | {r['model']} | {r['tta']} | {r['pairs']} | {err.mean():.2f} | {sp} | "
                     f"{frac(good)} | {frac(~good)} |")
    if len(results) > 1:
        err = np.concatenate([r["error"] for r in results.values()])
        conf = np.concatenate([r["confidence"] for r in results.values()])
        good, warn = err < DEFAULTS.confidence.good_error, conf < DEFAULTS.confidence.low
        frac = lambda sel: f"{int((warn & sel).sum())} / {int(sel.sum())}"
        lines.append(f"| all rows | | | {len(err)} | {err.mean():.2f} | {spearman(list(conf), list(err)):.2f} | "
                     f"{frac(good)} | {frac(~good)} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
