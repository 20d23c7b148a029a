"""Automatic model choice: which shipped model `--model auto` picks, per data set.

    python bench/model_choice.py [--data DIR] [--sets val,test,other] [--max-pairs N]

For each pair the pipeline's own choose_model stage: for two whole shapes the models' spectral
distances (model_choice.spectral_distances), for a partial A those of B alone (or the
partial-shape models' unsupervised losses, no TTA, with model_choice.partial_by_template
false), and the model chosen. Validation pairs are made of training shapes (FAUST_r
tr_reg_000-079, SMAL_r train.txt; 12 evenly spaced pairs each), which is where the rule was
chosen; test pairs are every FAUST_r and SMAL_r test pair and every SHREC'16 partial shape
with its full shape (humans: david, michael, victoria; the others are animals and a centaur).
Other-source pairs (--sets other) are shapes no model was trained on in the form given:
FAUST_r and SMAL_r training shapes decimated to half their faces (about 2.5k vertices),
midpoint-subdivided once (about 20k), stretched 4x along x and decimated to half its faces
(anisotropic triangles), or turned and rescaled, each matched to another training
shape of its kind; the SHREC'16 full people and animals (TOSCA) among themselves; the CC0
MakeHuman body (3k and 13k). Each row says whether the kind was routed right (people to faust,
animals to smal).
Results go to bench/results/model_choice.json; a table is printed.
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "src"))
sys.path.insert(0, HERE)

from accuracy import cpu_name, dataset_pairs, git_commit, subset  # noqa: E402
from fmatch_cli.matching import Matcher  # noqa: E402
from fmatch_cli.matching.pipeline import PairState, choose_model, detect_partial, load  # noqa: E402

HUMANS = ("david", "michael", "victoria")


def validation_pairs(data, n=12):
    faust = [os.path.join(data, "FAUST_r", "off", f"tr_reg_{i:03d}.off") for i in range(80)]
    with open(os.path.join(data, "SMAL_r", "train.txt")) as fh:
        smal = [os.path.join(data, "SMAL_r", "off", ln.strip() + ".off") for ln in fh if ln.strip()]
    out = {}
    for name, shapes in (("FAUST_r validation (training shapes)", faust), ("SMAL_r validation (training shapes)", smal)):
        pairs = [(shapes[i], shapes[j]) for i in range(len(shapes)) for j in range(i + 1, len(shapes))]
        out[name] = subset(pairs, n)
    return out


def remade(path, how, folder, seed):
    """The mesh at path remade as `how` (decimate, subdivide, turn) into folder; its path."""
    import igl
    import trimesh

    from fmatch_cli.geometry.rigid import random_rotation
    from fmatch_cli.io.mesh import load_mesh

    m = load_mesh(path)
    v, f = m.vertices, m.faces
    if how == "decimate":
        v, f = igl.decimate(np.asfortranarray(v), np.asfortranarray(f.astype(np.int32)), len(f) // 2)[:2]
    elif how == "subdivide":
        v, f = trimesh.remesh.subdivide(v, f)
    elif how == "anisotropic":  # stretched 4x along x, decimated to half its faces, stretched back
        s = np.array([4.0, 1.0, 1.0])
        v, f = igl.decimate(np.asfortranarray(v * s), np.asfortranarray(f.astype(np.int32)), len(f) // 2)[:2]
        v = v / s
    elif how == "turn":
        v = 37.0 * v @ random_rotation(np.random.default_rng(seed)).T + [5.0, -2.0, 1.0]
    out = os.path.join(folder, f"{os.path.splitext(os.path.basename(path))[0]}_{how}.obj")
    trimesh.Trimesh(v, f, process=False).export(out)
    return out


def routed(chosen: str, kind: str) -> str:
    """'right', 'right, as a part' (the kind's partial-shape model: A was taken as a part of B) or
    'wrong (MODEL)' for the model chosen for a pair of `kind` (human: faust, animal: smal)."""
    right = "faust" if kind == "human" else "smal"
    return "right" if chosen == right else "right, as a part" if chosen == right + "_partial" else f"wrong ({chosen})"


def other_pairs(data, folder, per_kind=8):
    """{label: [(A, B, kind)]}: other-source pairs (module docstring); kind 'human' or 'animal'."""
    faust = [os.path.join(data, "FAUST_r", "off", f"tr_reg_{i:03d}.off") for i in range(80)]
    with open(os.path.join(data, "SMAL_r", "train.txt")) as fh:
        smal = [os.path.join(data, "SMAL_r", "off", ln.strip() + ".off") for ln in fh if ln.strip()]
    out = {}
    for kind, shapes in (("human", faust), ("animal", smal)):
        picks = [shapes[i] for i in np.linspace(0, len(shapes) - 1, per_kind).astype(int)]
        for n, how in enumerate(("decimate", "subdivide", "anisotropic", "turn")):
            pairs = [(remade(a, how, folder, seed=k), picks[(k + 1) % len(picks)], kind)
                     for k, a in enumerate(picks)]
            said = {"turn": "turned", "anisotropic": "anisotropically remeshed"}.get(how, how + "d")
            out[f"{kind}s of training shapes, {said}"] = pairs
    null = os.path.join(data, "SHREC16", "null")
    for kind, names in (("human", ("david", "michael", "victoria")), ("animal", ("cat", "dog", "horse", "wolf"))):
        files = [os.path.join(null, n + ".off") for n in names]
        out[f"SHREC'16 full {kind}s"] = [(a, b, kind) for i, a in enumerate(files) for b in files[i + 1:]]
    cc0 = os.path.join(HERE, "..", "examples", "meshes")
    out["CC0 MakeHuman body"] = [
        (os.path.join(cc0, "human_rest_3k.obj"), os.path.join(cc0, "human_run01_3k.obj"), "human"),
        (os.path.join(cc0, "full", "human_rest.obj"), os.path.join(cc0, "full", "human_run01.obj"), "human")]
    return out


def test_pairs(data, max_pairs):
    out = {}
    for ds, label in (("faust", "FAUST_r test"), ("smal", "SMAL_r test"), ("shrec_cuts", "SHREC'16 cuts"),
                      ("shrec_holes", "SHREC'16 holes")):
        out[label] = [(a, b) for a, b, _, _ in subset(dataset_pairs(data, ds), max_pairs)]
    return out


def choices(matcher, pairs, label):
    rows = []
    for n, (a, b) in enumerate(pairs):
        t = time.perf_counter()
        state = PairState(a, b)
        for stage in (load, detect_partial):
            state = stage(state, matcher)
        t0 = time.perf_counter()
        state = choose_model(state, matcher)  # the pipeline's own stage
        name = state.model_name
        scores = state.info.get("model_distances") or state.info.get("model_losses")
        rows.append(dict(a=os.path.basename(a), b=os.path.basename(b), chosen=name,
                         by="spectra" if "model_distances" in state.info else "loss", scores=scores,
                         seconds=time.perf_counter() - t0))
        print(f"  [{label}] {n + 1}/{len(pairs)} {rows[-1]['a']} -> {rows[-1]['b']}: {name} {scores} "
              f"({time.perf_counter() - t:.1f} s)", flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--sets", default="val,test")
    ap.add_argument("--max-pairs", type=int, default=10 ** 9, help="evenly spaced subset of each test set")
    ap.add_argument("--cache-dir", default=None)
    args = ap.parse_args()
    if not os.path.isdir(args.data):
        sys.exit(f"benchmark data not found at {args.data}: set FMATCH_DATA or --data")
    import torch

    torch.set_num_threads(1)
    matcher = Matcher("auto", tta=0, cache_dir=args.cache_dir)
    groups = {}
    if "val" in args.sets:
        groups.update(validation_pairs(args.data))
    if "test" in args.sets:
        groups.update(test_pairs(args.data, args.max_pairs))
    kinds = {}
    if "other" in args.sets:
        work = tempfile.mkdtemp(prefix="fmatch-model-choice-")
        for label, pairs in other_pairs(args.data, work).items():
            groups[label] = [(a, b) for a, b, _ in pairs]
            kinds[label] = pairs[0][2]
    res_path = os.path.join(HERE, "results", "model_choice.json")
    results = json.load(open(res_path)) if os.path.exists(res_path) else {}
    argv = sys.argv[1:]
    if "--cache-dir" in argv:  # the cache folder changes no result; no machine's paths in the record
        i = argv.index("--cache-dir")
        argv = argv[:i] + argv[i + 2:]
    cmd = "python bench/model_choice.py " + " ".join(argv)
    for label, pairs in groups.items():
        rows = choices(matcher, pairs, label)
        count = collections.Counter(r["chosen"] for r in rows)
        if label.startswith("SHREC") and label not in kinds:  # per class kind: humans should get faust
            count = collections.Counter(
                ("human " if any(h in r["a"] for h in HUMANS) else "other ") + r["chosen"] for r in rows)
        if label in kinds:  # routed right: people to faust, animals to smal (or their partial-shape models)
            count = collections.Counter(routed(r["chosen"], kinds[label]) for r in rows)
        results[label] = dict(pairs=len(rows), chosen=dict(count), median_seconds=float(np.median(
            [r["seconds"] for r in rows])), command=cmd, cpu=cpu_name(), commit=git_commit(), per_pair=rows)
    os.makedirs(os.path.dirname(res_path), exist_ok=True)
    with open(res_path + ".tmp", "w") as fh:
        json.dump(results, fh, indent=1)
    os.replace(res_path + ".tmp", res_path)
    print("| pairs | n | chosen | s / pair (choice) |\n|---|---|---|---|")
    for label, r in results.items():
        print(f"| {label} | {r['pairs']} | {', '.join(f'{k} {v}' for k, v in sorted(r['chosen'].items()))} | "
              f"{r['median_seconds']:.2f} |")


if __name__ == "__main__":
    main()
