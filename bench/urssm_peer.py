"""URSSM (Cao, Roetzer, Bernard: "Unsupervised Learning of Robust Spectral Shape Matching",
SIGGRAPH 2023) from its released code and checkpoints, one pair per fresh process, scored by
fmatch's evaluation: a measured peer for the learned path. URSSM is not a dependency of fmatch and
none of its code is in this repository: it is imported from a checkout of its repository given by
--urssm DIR (or URSSM_DIR), whose commit is recorded.

Each pair runs `python bench/urssm_peer.py --one A B OUT ...` in a fresh process, timed from
outside (whole process: start, imports, model load, preprocessing, map), one thread as fmatch's
own timings. That child does what URSSM's test.py does for one pair, from scratch, with URSSM's own
functions: read both OFF files (utils.shape_util.read_shape), centre and scale them to unit area
as its preprocess.py does by default, spectral operators with k = num_evecs (200) into an empty
temporary cache (datasets/shape_dataset.get_spectral_ops), its FMNetModel built from
options/test/<dataset>.yaml with the checkpoint loaded on the CPU, and FMNetModel.validate_single
without test-time refinement (the yaml's `refine` is dropped): FAUST_r through the permutation,
Cxy and fmap2pointmap; SMAL_r (`non-isometric: true`, xyz input) by the nearest neighbour of the
features. Shape x is B and shape y is A, so URSSM's map y -> x is fmatch's p2p_ab.

Checkpoints (in DIR/checkpoints): FAUST_r uses faust.pth, or faust_scape.pth where faust.pth is
absent (trained on FAUST_r + SCAPE_r, the same architecture: WKS input, 128 channels in, 256 out);
the output and --json say which. SMAL_r uses smal.pth (xyz input, 3 channels in, 256 out).

Setup (URSSM's inference requirements beside fmatch; torch stays as it is):

    git clone https://github.com/dongliangcao/Unsupervised-Learning-of-Robust-Spectral-Shape-Matching urssm
    pip install potpourri3d robust_laplacian scikit-learn pyyaml tqdm trimesh networkx matplotlib open3d-cpu

Run:

    python bench/urssm_peer.py --urssm urssm --dataset faust --n 10 [--json urssm_faust.json]
    python bench/urssm_peer.py --urssm urssm --pairs bench/val_pairs/smal_heldout.txt

Prints each pair's mean geodesic error x100 and seconds, and the means; skips when URSSM, its
requirements or the data are absent. `urssm_time(a, b, urssm_dir, dataset)` is the seconds of one
such process, for bench/speed.py.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
DATASETS = ("faust", "smal")
REQUIREMENTS = ("potpourri3d", "robust_laplacian", "sklearn", "yaml", "tqdm", "trimesh", "networkx",
                "matplotlib", "open3d")
ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def checkpoint(urssm_dir: str, dataset: str) -> str:
    """The released checkpoint for a dataset: faust.pth (else faust_scape.pth) or smal.pth."""
    names = ["faust.pth", "faust_scape.pth"] if dataset == "faust" else ["smal.pth"]
    for name in names:
        path = os.path.join(urssm_dir, "checkpoints", name)
        if os.path.isfile(path):
            return path
    raise FileNotFoundError(f"no URSSM checkpoint for {dataset} in {urssm_dir}/checkpoints ({' or '.join(names)})")


def urssm_commit(urssm_dir: str) -> str | None:
    out = subprocess.run(["git", "-C", urssm_dir, "rev-parse", "HEAD"], capture_output=True, text=True)
    return out.stdout.strip() or None


def one_command(a, b, out, urssm_dir, dataset, ckpt=None) -> list[str]:
    return [sys.executable, os.path.abspath(__file__), "--one", a, b, out, "--urssm", os.path.abspath(urssm_dir),
            "--dataset", dataset, "--ckpt", os.path.abspath(ckpt or checkpoint(urssm_dir, dataset))]


def run_pair(a, b, out, urssm_dir, dataset, ckpt=None) -> float:
    """Wall seconds of one fresh child process mapping A -> B into out (bench/speed.py's `timed`)."""
    if HERE not in sys.path:
        sys.path.insert(0, HERE)
    from speed import timed

    return timed(one_command(a, b, out, urssm_dir, dataset, ckpt), dict(os.environ, **ONE_THREAD))[0]


def urssm_time(a: str, b: str, urssm_dir: str, dataset: str) -> float:
    """Whole-process wall seconds of URSSM on the pair A -> B (dataset: faust or smal, choosing the
    checkpoint and test settings), the map written to a temporary file and dropped."""
    with tempfile.TemporaryDirectory() as tmp:
        return run_pair(a, b, os.path.join(tmp, "p2p.txt"), urssm_dir, dataset)


def _child(a, b, out, urssm_dir, dataset, ckpt):
    """One pair as URSSM's test.py runs it (FMNetModel.validate_single, no refinement); writes
    p2p_ab (vertex of B for each vertex of A, 0-based, one per line) to out."""
    import torch
    import yaml

    torch.set_num_threads(1)
    sys.path.insert(0, urssm_dir)
    from models.fmnet_model import FMNetModel
    from utils.geometry_util import laplacian_decomposition
    from utils.logger import AvgTimer
    from utils.shape_util import read_shape

    # datasets/__init__.py imports torchvision (training transforms only): load the module by path
    spec = importlib.util.spec_from_file_location("urssm_shape_dataset",
                                                  os.path.join(urssm_dir, "datasets", "shape_dataset.py"))
    shape_dataset = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(shape_dataset)

    with open(os.path.join(urssm_dir, "options", "test", f"{dataset}.yaml")) as fh:
        opt = yaml.safe_load(fh)
    num_evecs = opt["datasets"]["test_dataset"]["num_evecs"]
    with tempfile.TemporaryDirectory() as cache:
        def item(path):
            verts, faces = read_shape(path)
            verts -= np.mean(verts, axis=0)  # preprocess.py's normalisation: centred, unit area
            verts /= laplacian_decomposition(verts=verts, faces=faces, k=1)[-1]
            shape = {"name": os.path.splitext(os.path.basename(path))[0],
                     "verts": torch.from_numpy(verts).float(), "faces": torch.from_numpy(faces).long()}
            return shape_dataset.get_spectral_ops(shape, num_evecs=num_evecs, cache_dir=cache)

        data = torch.utils.data.default_collate([{"first": item(b), "second": item(a)}])  # x = B, y = A
        opt.pop("refine", None)  # no test-time refinement
        opt.update(is_train=False, num_gpu=0, dist=False, path={"resume_state": None}, val={})
        opt["networks"]["feature_extractor"]["cache_dir"] = cache
        model = FMNetModel(opt)
        model.resume_model(torch.load(ckpt, map_location="cpu", weights_only=True), net_only=True, verbose=False)
        model.eval()  # as FMNetModel.validation
        model.networks["permutation"].hard = True
        if "fmap_net" in model.networks:
            model.networks["fmap_net"].bidirectional = False
        with torch.no_grad():
            p2p, _, _ = model.validate_single(data, AvgTimer())
    np.savetxt(out, p2p.cpu().numpy().astype(np.int64), fmt="%d")


def score(a, b, ga, gb, p2p_path) -> float:
    """Mean geodesic error x100 of the map A -> B in p2p_path, as bench/pyfm_peer.py scores."""
    from fmatch_cli.evaluate import GeodesicDistances, geodesic_errors
    from fmatch_cli.io.map_files import read_map, read_vertex_list
    from fmatch_cli.io.mesh import read_off

    va, _ = read_off(a)
    vb, fb = read_off(b)
    p2p_ab = read_map(p2p_path, n_source=len(va), n_target=len(vb), source_name=a)
    geo = GeodesicDistances(vb, fb)
    return float(geodesic_errors(None, None, p2p_ab, read_vertex_list(ga), read_vertex_list(gb), geo=geo).mean() * 100)


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--one":
        ap = argparse.ArgumentParser(prog="urssm_peer.py --one")
        ap.add_argument("a")
        ap.add_argument("b")
        ap.add_argument("out")
        ap.add_argument("--urssm", required=True)
        ap.add_argument("--dataset", choices=DATASETS, required=True)
        ap.add_argument("--ckpt", required=True)
        args = ap.parse_args(sys.argv[2:])
        return _child(args.a, args.b, args.out, args.urssm, args.dataset, args.ckpt)
    ap = argparse.ArgumentParser(description="URSSM (released code and checkpoints) as a measured peer")
    ap.add_argument("--urssm", default=os.environ.get("URSSM_DIR"),
                    help="a checkout of URSSM's repository [env URSSM_DIR]")
    ap.add_argument("--pairs", default=None,
                    help="a pairs file of shape names (bench/val_pairs/*.txt; SMAL_r where its name starts with "
                         "'smal', else FAUST_r)")
    ap.add_argument("--dataset", choices=DATASETS, default=None, help="test pairs of FAUST_r or SMAL_r")
    ap.add_argument("--n", type=int, default=10, help="the first N test pairs of --dataset (bench/accuracy.py's order)")
    ap.add_argument("--ckpt", default=None, help="checkpoint [default: the dataset's released one, see above]")
    ap.add_argument("--json", default=None, help="write per-pair seconds and errors, URSSM's commit and the CPU")
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    args = ap.parse_args()
    if bool(args.pairs) == bool(args.dataset):
        ap.error("give one of --pairs FILE or --dataset faust|smal")
    if not args.urssm or not os.path.isfile(os.path.join(args.urssm, "models", "fmnet_model.py")):
        sys.exit(f"URSSM not found at {args.urssm or '(none given)'}: clone its repository and pass --urssm DIR "
                 "or set URSSM_DIR; nothing measured")
    missing = [m for m in REQUIREMENTS if importlib.util.find_spec(m) is None]
    if missing:
        sys.exit(f"URSSM's requirements are missing ({', '.join(missing)}; see this file's docstring); "
                 "nothing measured")
    if not os.path.isdir(args.data):
        sys.exit(f"benchmark data not found at {args.data}: set FMATCH_DATA or --data")
    sys.path.insert(0, os.path.join(HERE, "..", "src"))
    sys.path.insert(0, HERE)
    from accuracy import cpu_name, dataset_pairs, val_pairs

    if args.pairs:
        dataset = "smal" if os.path.basename(args.pairs).startswith("smal") else "faust"
        pairs = val_pairs(args.data, args.pairs)
    else:
        dataset = args.dataset
        pairs = dataset_pairs(args.data, dataset)[:args.n]
    try:
        ckpt = os.path.abspath(args.ckpt or checkpoint(args.urssm, dataset))
    except FileNotFoundError as exc:
        sys.exit(f"{exc}; nothing measured")
    commit, cpu = urssm_commit(args.urssm), cpu_name()
    note = " (faust.pth is absent: FAUST_r + SCAPE_r model)" if os.path.basename(ckpt) == "faust_scape.pth" else ""
    print(f"URSSM {commit} on {dataset}, checkpoint {os.path.basename(ckpt)}{note}, {cpu}", flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n, (a, b, ga, gb) in enumerate(pairs):
            out = os.path.join(tmp, f"p2p{n}.txt")
            seconds = run_pair(a, b, out, args.urssm, dataset, ckpt)
            name_a, name_b = (os.path.splitext(os.path.basename(p))[0] for p in (a, b))
            rows.append(dict(a=name_a, b=name_b, seconds=round(seconds, 3), error=score(a, b, ga, gb, out)))
            print(f"{name_a} {name_b} {rows[-1]['error']:.2f} ({seconds:.1f} s)", flush=True)
    errors, secs = [r["error"] for r in rows], [r["seconds"] for r in rows]
    print(f"mean {np.mean(errors):.2f} over {len(rows)} pairs, {np.mean(secs):.1f} s per pair (median "
          f"{np.median(secs):.1f})")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(dict(method="URSSM (released checkpoint, no test-time refinement)", dataset=dataset,
                           checkpoint=os.path.basename(ckpt) + note, urssm_commit=commit, cpu=cpu,
                           command="python bench/urssm_peer.py " + " ".join(sys.argv[1:]),
                           mean_error=float(np.mean(errors)), pairs=rows), fh, indent=1)


if __name__ == "__main__":
    main()
