"""Posed-parts validation: parts of training shapes matched to training shapes in another pose.

    python bench/posed_parts.py [--data DIR] [--pairs 16] [--jobs 2] [--tta auto] [--set KEY=VALUE ...]

The set a partial scan in another pose than its template is judged on, built from *training*
shapes only (FAUST_r tr_reg_000-079, SMAL_r train.txt). For each of --pairs pairs per dataset,
X is cut twice, and each part is matched to a full Y in another pose with the default command's
path (`Matcher.match(A, B)`, partial detected):

- a plane cut keeping 50-65% or 65-80% of X's area (alternating by pair),
- 4-5 geodesic holes keeping 65-75%, or 6-7 keeping 75-85% (alternating by pair);
- Y: for people, another pose of X's subject (the first half of the pairs) or another subject in
  another pose (the second half); for animals, another training animal.

With --near the parts keep nearly all of X (a cut keeping 85-92% or 90-97%, 1-2 or 2-3 holes
keeping the same), where the 90% area rule (partial.area_ratio) decides whether A is a part.

Each part is scored by the mean geodesic error x100 on Y over X's ground-truth points that the
part keeps, and by the coverage IoU: the mean of the area-weighted IoUs inside and outside of
the region of B that `fmatch match` reports (`coverage`) against the region the ground-truth
map covers (coverage.coverage_mask of its hits). The summary gives cuts and holes, people and
animals, the calibration rule's two counts (maps at confidence >= 0.8 with error under 5; maps
with error over 15 at confidence >= 0.5) and the seconds per part. Results go to
bench/results/posed_parts.json under --label. The part files are written once into --work
(default: a temporary folder) and are the same on every run: a fixed seed, not the training
pool's nor bench/partial_val.py's. With --work, each part's row is also appended to
--work/rows-LABEL.jsonl as it is scored, and a rerun with the same --work and --label scores only
the parts missing there (an interrupted run resumes).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "src"))
sys.path.insert(0, HERE)

from accuracy import cpu_name, git_commit  # noqa: E402
from coverage import write_off  # noqa: E402
from partial_val import training_names  # noqa: E402

SEED = 37037
CUT_BANDS = ((0.5, 0.65), (0.65, 0.8))            # shares of the area a cut keeps, by pair parity
HOLE_BANDS = (((4, 5), (0.65, 0.75)), ((6, 7), (0.75, 0.85)))  # (hole counts, shares kept)
NEAR_CUT_BANDS = ((0.85, 0.92), (0.9, 0.97))      # --near: parts that keep nearly all of X
NEAR_HOLE_BANDS = (((1, 2), (0.85, 0.92)), ((2, 3), (0.9, 0.97)))


def pick_pair(rng, names, ds, i, n_pairs):
    """(x, y, target) of pair i: y in another pose than x."""
    x = names[int(rng.integers(len(names)))]
    if ds != "faust":
        y = names[int(rng.choice([j for j in range(len(names)) if names[j] != x]))]
        return x, y, "other animal"
    subject, pose = divmod(int(x[-3:]), 10)
    other_pose = int(rng.choice([p for p in range(10) if p != pose]))
    if i < n_pairs // 2:
        return x, f"tr_reg_{10 * subject + other_pose:03d}", "same person"
    other_subject = int(rng.choice([s for s in range(8) if s != subject]))
    return x, f"tr_reg_{10 * other_subject + other_pose:03d}", "other person"


def posed_parts(data, n_pairs, work, sets=("faust", "smal"), seed=SEED, near=False):
    """[dict(name, set, target, kind, keep, a, b, gt_a, gt_b)]: gt_a indexes the part's vertices,
    gt_b Y's, both for the ground-truth points the part keeps."""
    from fmatch_cli.io.map_files import read_vertex_list
    from fmatch_cli.io.mesh import face_areas, load_mesh
    from fmatch_cli.train.partial_shapes import geodesic_holes, plane_cut

    out = []
    for ds in sets:
        root = os.path.join(data, "FAUST_r" if ds == "faust" else "SMAL_r")
        names = training_names(data, ds)
        rng = np.random.default_rng([seed, len(ds)])
        for i in range(n_pairs):
            x, y, target = pick_pair(rng, names, ds, i, n_pairs)
            mx = load_mesh(os.path.join(root, "off", x + ".off"))
            vx = read_vertex_list(os.path.join(root, "corres", x + ".vts"))
            vy = read_vertex_list(os.path.join(root, "corres", y + ".vts"))
            total = float(face_areas(mx.vertices, mx.faces).sum())
            counts, hole_keep = (NEAR_HOLE_BANDS if near else HOLE_BANDS)[i % 2]
            cut_keep = (NEAR_CUT_BANDS if near else CUT_BANDS)[i % 2]
            for kind in ("cut", "holes"):
                if kind == "cut":
                    kept, faces = plane_cut(mx.vertices, mx.faces, rng, keep=cut_keep)
                else:
                    kept, faces = geodesic_holes(mx.vertices, mx.faces, rng, n_holes=counts, keep=hole_keep)
                name = f"{ds}_{i:02d}_{x}_{kind}"
                path = os.path.join(work, name + ".off")
                if not os.path.exists(path):
                    write_off(path, mx.vertices[kept], faces)
                pos = np.full(mx.n_original, -1)
                pos[mx.kept[kept]] = np.arange(len(kept))
                inside = pos[vx] >= 0
                out.append(dict(name=name, set=ds, target=target, kind=kind, y=y, a=path,
                                b=os.path.join(root, "off", y + ".off"), gt_a=pos[vx][inside], gt_b=vy[inside],
                                keep=round(float(face_areas(mx.vertices[kept], faces).sum()) / total, 3),
                                vertices=len(kept)))
    return out


_MATCHER = None


def _init(tta, values):
    global _MATCHER
    import torch

    from fmatch_cli.matching import Matcher
    from fmatch_cli.settings import DEFAULTS, with_values

    torch.set_num_threads(1)
    _MATCHER = Matcher(tta=tta, settings=with_values(DEFAULTS, values))


def score(part):
    """One part's row: error, coverage IoU, confidence, what the pipeline decided, seconds."""
    from fmatch_cli.io.mesh import load_mesh
    from fmatch_cli.matching.coverage import coverage_mask, region_iou, vertex_areas

    t = time.perf_counter()
    res = _MATCHER.match(part["a"], part["b"])
    seconds = time.perf_counter() - t
    if part.get("maps"):
        save_map(os.path.join(part["maps"], part["name"] + ".npy"), res.p2p_ab)
    mb = load_mesh(part["b"])
    verts, faces = file_numbering(mb)
    err = part_error(mb, res.p2p_ab, part)
    iou = None
    if res.coverage_b is not None:
        areas = vertex_areas(verts, faces)
        truth = coverage_mask(part["gt_b"], verts, faces)
        iou = 0.5 * (region_iou(res.coverage_b, truth, areas) + region_iou(~res.coverage_b, ~truth, areas))
    info = res.info
    return dict(name=part["name"], set=part["set"], target=part["target"], kind=part["kind"], y=part["y"],
                keep=part["keep"], vertices=part["vertices"], error=err,
                iou=None if iou is None else round(iou, 4), confidence=round(float(res.confidence), 3),
                partial=info.get("partial"), model=info.get("model"),
                rigid=(info.get("rigid") or {}).get("used"), anchored=(info.get("anchored") or {}).get("used"),
                placement=dict(rigid=info.get("rigid"), anchored=info.get("anchored")),
                tta_steps=info.get("tta_steps"), residuals=info.get("residuals"),
                area_ratio=info.get("area_ratio"), seconds=round(seconds, 2))


def file_numbering(mesh):
    """(vertices, faces) of a loaded mesh in its file's vertex numbering."""
    return mesh.vertices[mesh.to_cleaned], mesh.kept[mesh.faces]


def part_error(mesh_b, p2p_ab, part) -> float:
    """Mean geodesic error x100 on B (rounded to 3 places) of a part's map p2p_ab (file
    numbering) over the ground-truth points the part keeps."""
    from fmatch_cli.evaluate import geodesic_errors

    verts, faces = file_numbering(mesh_b)
    return round(100 * float(geodesic_errors(verts, faces, p2p_ab, part["gt_a"], part["gt_b"]).mean()), 3)


def save_map(path, p2p_ab):
    """p2p_ab (the part's vertices -> B's, file numbering) as .npy, written and renamed."""
    with open(path + ".tmp", "wb") as fh:
        np.save(fh, np.asarray(p2p_ab, dtype=np.int64))
    os.replace(path + ".tmp", path)


def summarise(rows):
    def stats(sub):
        err = np.array([r["error"] for r in sub])
        ious = [r["iou"] for r in sub if r["iou"] is not None]
        return dict(parts=len(sub), mean=round(float(err.mean()), 3), median=round(float(np.median(err)), 3),
                    over_10=int((err > 10).sum()), iou=round(float(np.mean(ious)), 4) if ious else None)

    out = {kind: stats([r for r in rows if r["kind"] == kind]) for kind in ("cut", "holes")}
    for key in sorted({(r["set"], r["target"], r["kind"]) for r in rows}):
        out[" ".join(key)] = stats([r for r in rows if (r["set"], r["target"], r["kind"]) == key])
    out["all"] = stats(rows)
    sure = [r for r in rows if r["confidence"] >= 0.8]
    out["confidence >= 0.8"] = dict(parts=len(sure), error_under_5=sum(r["error"] < 5 for r in sure))
    out["error > 15 at confidence >= 0.5"] = sum(r["error"] > 15 and r["confidence"] >= 0.5 for r in rows)
    secs = [r["seconds"] for r in rows]
    out["seconds"] = dict(median=round(float(np.median(secs)), 2), max=round(float(np.max(secs)), 2))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--sets", default="faust,smal")
    ap.add_argument("--pairs", type=int, default=16, help="pairs per dataset; each gives a cut and a holed part")
    ap.add_argument("--seed", type=int, default=SEED,
                    help=f"the parts' seed [{SEED}: the validation set; another: a set to fit on, in its own --work]")
    ap.add_argument("--near", action="store_true",
                    help="parts keeping 85-97%% of X (cuts; 1-3 holes), in their own --work: the 90%% area rule's edge")
    ap.add_argument("--tta", default="auto", help="auto (the default) or a step count")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="any setting, as fmatch match --set (repeatable)")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes, one torch thread each")
    ap.add_argument("--only", default=None, help="match only the parts whose name contains this")
    ap.add_argument("--work", default=None, help="folder for the part files [default: a temporary one]")
    ap.add_argument("--save-maps", action="store_true",
                    help="also write each part's map as --work/maps/LABEL/NAME.npy (for refitting the confidence)")
    ap.add_argument("--label", default=None, help="the row's name in posed_parts.json [default: from the flags]")
    ap.add_argument("--rescore", action="store_true",
                    help="match nothing: recompute the --label row's confidences from its recorded residuals "
                         "with the current confidence.partial weights, and its summary")
    args = ap.parse_args()
    if args.rescore:
        return rescore(args.label)
    if not os.path.isdir(args.data):
        sys.exit(f"benchmark data not found at {args.data}: set FMATCH_DATA or --data")
    from fmatch_cli.settings import parse_assignments

    tta = args.tta if args.tta == "auto" else int(args.tta)
    values = parse_assignments(args.set)
    label = args.label or (f"TTA {args.tta}" + "".join(f", {s}" for s in args.set))
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or tmp
        os.makedirs(work, exist_ok=True)
        parts = posed_parts(args.data, args.pairs, work, tuple(args.sets.split(",")), args.seed, args.near)
        if args.save_maps:
            maps = os.path.join(work, "maps", label)
            os.makedirs(maps, exist_ok=True)
            for p in parts:
                p["maps"] = maps
        if args.only:
            parts = [p for p in parts if args.only in p["name"]]
        done_file = os.path.join(work, f"rows-{label}.jsonl".replace(os.sep, "_"))
        done = _done_rows(done_file) if args.work else {}
        todo = [p for p in parts if p["name"] not in done]
        rows = [done[p["name"]] for p in parts if p["name"] in done]
        with open(done_file, "a") as log:
            for row in _rows(todo, args.jobs, tta, values):
                rows.append(row)
                log.write(json.dumps(row) + "\n")
                log.flush()
                print(_line(row, len(rows), len(parts)), flush=True)
        order = {p["name"]: i for i, p in enumerate(parts)}
        rows.sort(key=lambda r: order[r["name"]])
    summary = summarise(rows)
    print(label, json.dumps(summary, indent=1))
    out = os.path.join(HERE, "results", "posed_parts.json")
    old = json.load(open(out)) if os.path.exists(out) else {}
    argv = sys.argv[1:]
    if "--work" in argv:  # no machine's paths in the record
        argv[argv.index("--work") + 1] = "W"
    old[label] = dict(summary=summary, parts=rows, seed=args.seed, near=args.near, cpu=cpu_name(), commit=git_commit(),
                      command="python bench/posed_parts.py " + " ".join(argv))
    with open(out + ".tmp", "w") as fh:
        json.dump(old, fh, indent=1)
    os.replace(out + ".tmp", out)


def rescore(label):
    """posed_parts.json's row `label` with each partial A's confidence recomputed from its residuals."""
    from fmatch_cli.fmaps.confidence import partial_score

    out = os.path.join(HERE, "results", "posed_parts.json")
    results = json.load(open(out))
    entry = results[label]
    for row in entry["parts"]:
        if row["partial"]:  # a part taken as a whole shape keeps the full-shape confidence
            row["confidence"] = round(partial_score(row["residuals"], model=row["model"]), 3)
    entry["summary"] = summarise(entry["parts"])
    entry["rescored"] = dict(commit=git_commit(), command="python bench/posed_parts.py --rescore --label " + label)
    print(label, json.dumps(entry["summary"], indent=1))
    with open(out + ".tmp", "w") as fh:
        json.dump(results, fh, indent=1)
    os.replace(out + ".tmp", out)


def _done_rows(path):
    """The rows an interrupted run with this --work and --label already wrote (name -> row)."""
    rows = {}
    if os.path.exists(path):
        with open(path) as fh:
            for line in fh:
                try:
                    row = json.loads(line)
                except ValueError:  # a line cut off mid-write
                    continue
                rows[row["name"]] = row
    return rows


def _rows(parts, jobs, tta, values):
    """score(part) for each part, in order, in `jobs` worker processes."""
    if jobs > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(jobs, initializer=_init, initargs=(tta, values)) as pool:
            yield from pool.imap(score, parts)
    else:
        _init(tta, values)
        for part in parts:
            yield score(part)


def _line(row, n, total):
    return (f"  {n}/{total} {row['name']} -> {row['y']} ({row['target']}, keeps {row['keep']:.0%}): "
            f"{row['error']:.2f}, IoU {row['iou']}, confidence {row['confidence']}, model {row['model']}, "
            f"rigid {row['rigid']}, anchored {row['anchored']}, TTA {row['tta_steps']}, {row['seconds']:.1f} s")


if __name__ == "__main__":
    main()
