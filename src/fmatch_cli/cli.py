"""The `fmatch` command line: parse options, call one function, print the result.

Exit codes: 0 ok, 1 internal error, 2 usage error, 3 bad input, 4 bad checkpoint,
5 some items of a batch failed, 130 interrupted.
"""
from __future__ import annotations

import functools
import os
import sys
import warnings

import click

from . import __version__
from .errors import FmatchError
from .settings import DEFAULTS

_state = {"quiet": False}


def _console():
    from rich.console import Console

    return Console(stderr=True, quiet=_state["quiet"])


def _showwarning(message, category, filename, lineno, file=None, line=None):
    if not _state["quiet"]:
        click.echo(f"fmatch: warning: {message}", err=True)


def common_options(cache: bool = True, device: bool = True, cache_of: str = "spectral data"):
    """The shared options, each only where the command uses it: --quiet everywhere; --cache-dir
    and --no-cache where spectra (or exact geodesics) are cached; --device where a network runs.
    The wrapped function gets cache_dir (None with --no-cache), quiet and, with device, device."""

    def decorate(f):
        @functools.wraps(f)
        def wrapper(*args, quiet, **kw):
            from .spectral.cache import default_cache_dir

            _state["quiet"] = quiet
            if cache:
                cache_dir, no_cache = kw.pop("cache_dir"), kw.pop("no_cache")
                kw["cache_dir"] = None if no_cache else (cache_dir or default_cache_dir())
            return f(*args, quiet=quiet, **kw)

        w = click.option("--quiet", "-q", is_flag=True, help="No progress bars or warnings.")(wrapper)
        if device:
            w = click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto",
                             show_default=True, help="Where the network runs (auto: cuda when available).")(w)
        if cache:
            w = click.option("--no-cache", is_flag=True, help=f"Do not read or write the cache of {cache_of}.")(w)
            w = click.option("--cache-dir", type=click.Path(file_okay=False), default=None,
                             help=f"Cache folder of {cache_of} [default: $FMATCH_CACHE or ~/.cache/fmatch].")(w)
        return w

    return decorate


def _deprecated(old: str, new: str) -> None:
    """The warning for an option kept under its old name (silenced by --quiet, as all warnings)."""
    _showwarning(f"{old} is deprecated; use {new}", DeprecationWarning, None, None)


class TTASteps(click.ParamType):
    """--tta: 'auto' or a number of steps >= 0."""

    name = "auto|N"

    def convert(self, value, param, ctx):
        if value == "auto" or (isinstance(value, int) and value >= 0):
            return value
        try:
            steps = int(value)
        except (TypeError, ValueError):
            steps = -1
        if steps < 0:
            self.fail(f"'{value}': expected 'auto' or a number of steps >= 0", param, ctx)
        return steps


class _NoProgress:
    """What `progress` gives when no bar would show: the calls a bar takes, doing nothing
    (and importing no rich)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def add_task(self, *args, **kw):
        return 0

    def update(self, *args, **kw):
        pass


class HoleCount(click.ParamType):
    """--partial-holes: 'MIN-MAX' (1 <= MIN <= MAX <= 20), or one number for both."""

    name = "MIN-MAX"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        try:
            lo, _, hi = str(value).partition("-")
            lo, hi = int(lo), int(hi or lo)
        except ValueError:
            lo = hi = -1
        if not 1 <= lo <= hi <= 20:
            self.fail(f"'{value}': expected MIN-MAX with 1 <= MIN <= MAX <= 20", param, ctx)
        return lo, hi


def progress(quiet):
    """A rich progress bar on stderr when it is a terminal and not --quiet."""
    if quiet or not sys.stderr.isatty():
        return _NoProgress()
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    con = _console()
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeRemainingColumn(), TextColumn("{task.fields[info]}"),
                    console=con, disable=not con.is_terminal, transient=False)


def gt_options(f):
    """--gt-a, --gt-b, --gt identity and --geodesic, as `fmatch eval` and `fmatch view` take them."""
    f = click.option("--geodesic", type=click.Choice(["dijkstra", "exact"]), default="dijkstra", show_default=True,
                     help="Edge-graph Dijkstra (literature standard) or exact polyhedral geodesics (slow, cached).")(f)
    f = click.option("--gt", "gt_kind", type=click.Choice(["identity"]), default=None,
                     help="'identity': vertex i of A corresponds to vertex i of B (same vertex order).")(f)
    f = click.option("--gt-b", type=click.Path(dir_okay=False),
                     help="Ground truth on B: vertex list (line k <-> line k of --gt-a).")(f)
    return click.option("--gt-a", type=click.Path(dir_okay=False),
                        help="Ground truth on A: vertex list (.vts 1-based, .txt/.npy 0-based) or SHREC'16 .baryc_gt.")(f)


def check_gt_options(gt_a, gt_b, gt_kind, required=True):
    """The usage rules of the ground-truth options (a usage error, exit 2)."""
    if gt_kind and (gt_a or gt_b):
        raise click.UsageError("--gt identity excludes --gt-a/--gt-b")
    if required and not gt_kind and not gt_a:
        raise click.UsageError("ground truth needed: --gt-a/--gt-b, or --gt identity")
    if gt_b and not gt_a:
        raise click.UsageError("--gt-b needs --gt-a")
    if gt_a and str(gt_a).lower().endswith(".baryc_gt") and gt_b:
        raise click.UsageError("--gt-b is not used with a .baryc_gt ground truth on A")
    if gt_a and not str(gt_a).lower().endswith(".baryc_gt") and not gt_b:
        raise click.UsageError("--gt-b is needed with a vertex list on A")


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="fmatch")
def cli():
    """fmatch: dense non-rigid 3D shape matching (deep functional maps).

    A map "A -> B" has one entry per vertex of A (0-based, in A's file order)
    giving its matched vertex of B.
    """


@cli.command()
@click.argument("paths", nargs=-1, required=True, type=click.Path())
@click.option("--k", "k", default=200, show_default=True, type=click.IntRange(2, 2000),
              help="Number of Laplace-Beltrami eigenfunctions.")
@click.option("--jobs", "-j", default=1, show_default=True, type=click.IntRange(1, 256),
              help="Parallel worker processes.")
@common_options(device=False)
def preprocess(paths, k, jobs, cache_dir, quiet):
    """Compute and cache the spectral data of meshes (files or folders).

    The result table goes to stdout; progress (on a terminal), warnings and one
    error line per failed file go to stderr. Exit 3 when every file is bad input,
    5 when only some failed.
    """
    from .io.mesh import find_meshes
    from .spectral.preprocess import preprocess_files

    files = find_meshes(paths)
    if not files:
        raise FmatchError("no mesh files found in " + ", ".join(paths))
    with progress(quiet) as bar:
        task = bar.add_task("preprocess", total=len(files), info="")

        def done(row):
            bar.update(task, advance=1, info=row["path"].split("/")[-1])

        rows = preprocess_files(files, k=k, cache_dir=cache_dir, jobs=jobs, on_done=done)
    failed = [r for r in rows if r["error"]]
    for r in rows:
        for w in r["warnings"]:
            _showwarning(w, None, None, None)
    if not quiet:
        from rich.console import Console
        from rich.table import Table

        table = Table("mesh", "vertices", "faces", "seconds", "cache")
        for r in rows:
            if r["error"]:
                table.add_row(r["path"], "-", "-", f"{r['seconds']:.2f}", "error")
            else:
                table.add_row(r["path"], str(r["vertices"]), str(r["faces"]), f"{r['seconds']:.2f}",
                              "hit" if r["hit"] else "computed")
        out = Console()
        if not out.is_terminal:  # piped: wide enough that paths are never cut
            out = Console(width=max(100, max(len(r["path"]) for r in rows) + 60))
        out.print(table)
    for r in failed:
        click.echo(f"fmatch: error: {r['error']}", err=True)
    if failed:
        if len(files) == 1:
            sys.exit(failed[0].get("code", 3) or 3)
        sys.exit(5 if len(failed) < len(files) else 3)


@cli.command()
@click.option("--data", required=True, type=click.Path(),
              help="Folder of training meshes (or a dataset with off/). Without --split, its train.txt "
                   "is the split when there is one; otherwise every mesh is used (with a warning).")
@click.option("--split", type=click.Path(), default=None,
              help="File listing the shape names (file stems) to train on, one per line "
                   "[default: DATA/train.txt where it exists].")
@click.option("--steps", default=5000, show_default=True, type=click.IntRange(1),
              help="Training steps (one random pair each); also the length of the cosine schedule.")
@click.option("--out", "-o", "out", default="fmatch_model.pt", show_default=True, type=click.Path(),
              help="Checkpoint file (written every --checkpoint-every seconds and at the end).")
@click.option("--resume", is_flag=True,
              help="Continue exactly from --out (model, optimiser, schedule, random state) when it exists.")
@click.option("--init", "init", type=click.Path(dir_okay=False), default=None,
              help="Start from this checkpoint's weights (fresh optimiser and schedule). With --resume and "
                   "an existing --out the run resumes instead, with a warning.")
@click.option("--seed", default=0, show_default=True, type=int, help="Seed of the weights and of the pair order.")
@click.option("--input", "input_type", type=click.Choice(["wks", "xyz"]), default="wks", show_default=True,
              help="Network input: wave kernel signature (rigid- and pose-invariant) or coordinates "
                   "(with random rotation, scaling and noise; see --pose).")
@click.option("--pose", "pose", type=click.Choice(["canonical", "so3"]), default="canonical", show_default=True,
              help="With --input xyz: each shape in its principal-axis frame (training shapes upright, +y up; "
                   "match picks each shape's axis signs), jittered by small rotations; or any rotation.")
@click.option("--k", "k", default=200, show_default=True, type=click.IntRange(8, 2000),
              help="Laplace-Beltrami eigenfunctions of each shape (functional map size).")
@click.option("--lr", default=1e-3, show_default=True, type=float,
              help="Adam learning rate at the start of the cosine decay (to 1e-4).")
@click.option("--sample", default=800, show_default=True, type=click.IntRange(16),
              help="Vertices per shape on which the soft maps are formed (drawn by leverage).")
@click.option("--w-bij", default=1.0, show_default=True, type=float, help="Weight of the bijectivity loss.")
@click.option("--w-orth", default=1.0, show_default=True, type=float, help="Weight of the orthogonality loss.")
@click.option("--w-couple", default=1.0, show_default=True, type=float,
              help="Weight of the coupling loss (functional maps against the soft point maps).")
@click.option("--w-contrast", default=10.0, show_default=True, type=float,
              help="Weight of the vertex-wise contrastive loss.")
@click.option("--w-dirichlet", default=0.0, show_default=True, type=float,
              help="Dirichlet smoothness of the soft map (URSSM uses it for non-isometric data).")
@click.option("--checkpoint-every", default=300.0, show_default=True, type=click.FloatRange(0),
              help="Seconds between checkpoints.")
@click.option("--val-pairs", type=click.Path(dir_okay=False), default=None,
              help="'A B' shape names with ground truth in DATA/corres/*.vts: report their error while training and keep the best checkpoint as OUT.best.pt.")
@click.option("--val-every", default=500, show_default=True, type=click.IntRange(1), help="Steps between validations.")
@click.option("--nproc", default=1, show_default=True, type=click.IntRange(1, 256),
              help="Training processes on this machine (one core or GPU each); every step trains on one "
                   "pair per process and averages their gradients. Under torchrun, leave it at 1.")
@click.option("--bf16", is_flag=True,
              help="Run the network's linear layers in bfloat16 autocast (CPUs with AVX-512-bf16 or AMX, "
                   "CUDA devices with bf16); see docs/training.md.")
@click.option("--partial", "partial", default=0.0, show_default=True, type=click.FloatRange(0, 1),
              help="Share of the steps that pair a full shape with a partial shape (a plane cut or geodesic "
                   "holes) of another, from a pool made at the start; see docs/training.md.")
@click.option("--partial-variants", default=4, show_default=True, type=click.IntRange(1),
              help="With --partial: partial shapes per training shape in the pool (half plane cuts, half holes).")
@click.option("--partial-min-area", default=None, type=click.FloatRange(0, 0.8, min_open=True, max_open=True),
              help="With --partial: the smallest share of its shape's area a part keeps [default: 0.5 for plane "
                   "cuts, 0.6 for holes; at most 0.8 and 0.9 either way].")
@click.option("--partial-holes", default="1-3", show_default=True, type=HoleCount(),
              help="With --partial: the fewest and most holes of a holed part, as MIN-MAX.")
@click.option("--remesh", "remesh", default=0.0, show_default=True, type=click.FloatRange(0, 1),
              help="Share of the steps (of those without a partial shape) that pair a shape with a remeshed "
                   "copy of another (decimated, anisotropic, subdivided, denser on one side or noisy; 0.6-4x "
                   "its vertices), from a pool made at the start; see docs/training.md.")
@click.option("--remesh-variants", default=4, show_default=True, type=click.IntRange(1),
              help="With --remesh: remeshed copies per training shape in the pool.")
@common_options()
def train(data, split, steps, out, resume, init, seed, input_type, pose, k, lr, sample, w_bij, w_orth, w_couple,
          w_contrast, w_dirichlet, checkpoint_every, val_pairs, val_every, nproc, bf16, partial, partial_variants,
          partial_min_area, partial_holes, remesh, remesh_variants, cache_dir, device, quiet):
    """Train the matcher without supervision on random pairs of shapes."""
    import os

    import torch

    from .train.distributed import TrainJob, is_main_process
    from .train.distributed import train as run_training
    from .train.trainer import TrainConfig, bf16_supported, find_split, select_device, training_files, validation_pairs

    if not is_main_process():  # torchrun ranks other than 0 print nothing
        quiet = _state["quiet"] = True
    torch.set_num_threads(1)
    from .io.map_files import check_writable

    if input_type != "xyz" and "--pose" in _given_options(click.get_current_context()):
        raise click.UsageError("--pose needs --input xyz (WKS input does not depend on rotations)")
    if val_pairs is None and "--val-every" in _given_options(click.get_current_context()):
        raise click.UsageError("--val-every needs --val-pairs")
    for opt in ("--partial-variants", "--partial-min-area", "--partial-holes"):
        if partial == 0 and opt in _given_options(click.get_current_context()):
            raise click.UsageError(f"{opt} needs --partial FRACTION > 0")
    if remesh == 0 and "--remesh-variants" in _given_options(click.get_current_context()):
        raise click.UsageError("--remesh-variants needs --remesh FRACTION > 0")
    if bf16 and not bf16_supported(select_device(device)):
        raise click.UsageError("--bf16: this device has no bfloat16 support (a CPU needs AVX-512-bf16 or AMX)")
    check_writable(out)  # before the training, not after it
    if init and resume and os.path.exists(out):
        _showwarning(f"--init {init} is ignored: --resume continues from {out}, which exists", None, None, None)
    if split is None:
        split = find_split(data)
        if split is None:
            _showwarning(f"{data} has no split file (train.txt) and no --split was given: training on every "
                         "mesh found, test shapes included; give --split to hold shapes out", None, None, None)
        else:
            _console().print(f"split: {split} (the data set's own; --split to choose another)")
    files = training_files(data, split)
    cfg = TrainConfig(steps=steps, lr=lr, k=k, sample=sample, input_type=input_type, seed=seed,
                      weights=dict(bij=w_bij, orth=w_orth, couple=w_couple, contrast=w_contrast,
                                   dirichlet=w_dirichlet),
                      checkpoint_every=checkpoint_every, bf16=bf16, partial=partial, partial_variants=partial_variants,
                      partial_min_area=partial_min_area, partial_holes=partial_holes, remesh=remesh,
                      remesh_variants=remesh_variants,
                      model=dict(rotation=pose) if input_type == "xyz" else {})
    con = _console()
    if resume and not os.path.exists(out):
        _console().print(f"--resume: {out} does not exist yet, so this is a new run")
    names = [os.path.splitext(os.path.basename(f))[0] for f in files]
    con.print(f"training on {len(files)} shapes ({names[0]} ... {names[-1]}), {steps} steps -> {out}")
    with progress(quiet) as bar:
        task = bar.add_task("train", total=steps, info="")
        t0, pool_task = [None], []

        def on_pool(done, total):
            if not pool_task:
                label = " and ".join(w for w, p in (("partial", partial), ("remeshed", remesh)) if p > 0)
                pool_task.append(bar.add_task(f"{label} shapes", total=total, info=""))
            bar.update(pool_task[0], completed=done)

        def on_step(step, st):
            import time as _t

            now = _t.perf_counter()
            if t0[0] is None:
                t0[0] = (now, step)
            rate = (step - t0[0][1]) / max(now - t0[0][0], 1e-9)
            if "val_error" in st:
                click.echo(f"step {step}: validation error x100 {st['val_error']:.2f}", err=True)
            terms = " ".join(f"{t} {st[t]:.2f}" for t in ("bij", "orth", "couple", "contrast", "dirichlet") if t in st)
            info = (f"loss {st['loss']:.2f} ({terms}) "
                    f"lambda {st['lambda_']:.1f} gamma {st['gamma']:.3f} {rate:.2f} step/s")
            bar.update(task, completed=step, info=info)
            if not con.is_terminal and not quiet and (step % 50 == 0 or step == steps):
                click.echo(f"step {step}/{steps} {info}", err=True)  # a log line where no live bar shows

        vals = []
        if val_pairs:
            root = data if os.path.isdir(os.path.join(data, "corres")) else os.path.dirname(data.rstrip("/"))
            vals = validation_pairs(root, val_pairs)
        job = TrainJob(files, cfg, out, cache_dir=cache_dir, device=device, resume=resume, init=init,
                       val_pairs=vals, val_every=val_every)
        res = run_training(job, nproc, on_step=on_step, log=con.print,
                           on_start=lambda step: bar.update(task, completed=step), on_pool=on_pool)
    learned, stats = res["learned"], res["stats"]
    con.print(f"saved {out} at step {res['step']}: lambda {learned['lambda_']:.2f}, gamma {learned['gamma']:.3f}"
              + (f", last loss {stats['loss']:.3f}" if stats else ""))


# expert flags kept under their old names (hidden): each sets one settings key
_SETTING_FLAGS = {"--tta-scope": "tta.scope", "--refine": "refine.start", "--feature-weight": "refine.feature_weight",
                  "--coord-weight": "pose.coord_weight", "--deform": "pose.deform", "--rigid": "partial.rigid",
                  "--anchored": "partial.anchored", "--one-way": "refine.both_ways", "--nearest": "refine.transport"}


def _hidden_setting_options(f):
    """The expert flags of earlier versions, hidden: each is one --set KEY=VALUE (a deprecation
    warning says which)."""
    hidden = [click.option("--tta-scope", type=click.Choice(["head", "last", "all"]), hidden=True),
              click.option("--refine", type=click.IntRange(0), hidden=True),
              click.option("--feature-weight", type=click.FloatRange(0), hidden=True),
              click.option("--coord-weight", type=click.FloatRange(0), hidden=True),
              click.option("--deform/--no-deform", default=None, hidden=True),
              click.option("--rigid/--no-rigid", default=None, hidden=True),
              click.option("--anchored/--no-anchored", default=None, hidden=True),
              click.option("--one-way", is_flag=True, default=None, hidden=True),
              click.option("--nearest", is_flag=True, default=None, hidden=True),
              click.option("--both", "both_old", is_flag=True, hidden=True, help="Deprecated name of --write-ba.")]
    for opt in hidden:
        f = opt(f)
    return f


def match_settings(config, assignments, flags: dict):
    """(Settings, given keys): the defaults, then --config FILE's values, then the hidden expert
    flags, then --set KEY=VALUE, later ones winning."""
    from .settings import DEFAULTS, parse_assignments, read_config, with_values

    values = dict(read_config(config)) if config else {}
    for opt, value in flags.items():
        key = _SETTING_FLAGS[opt]
        name = opt if value is not False else "--no-" + opt[2:]
        if opt in ("--one-way", "--nearest"):
            value = not value
        _deprecated(name, f"--set {key}={str(value).lower() if isinstance(value, bool) else value}")
        values[key] = value
    values.update(parse_assignments(assignments))
    return with_values(DEFAULTS, values), set(values)


@cli.command()
@click.argument("meshes", nargs=-1, type=click.Path(), metavar="[A B]")
@click.option("-o", "--out", type=click.Path(dir_okay=False), help="Output map A -> B (.txt or .npy).")
@click.option("--model", default="auto", show_default=True,
              help="Shipped model name (faust: humans, smal: animals; faust_partial, smal_partial: a partial "
                   "A), a checkpoint file, or auto: for each pair the shipped model whose unsupervised loss on it "
                   "is lowest, among the partial-shape models for a partial A.")
@click.option("--method", type=click.Choice(["network", "zoomout"]), default="network", show_default=True,
              help="zoomout: the axiomatic WKS + ZoomOut baseline, no trained model.")
@click.option("--tta", default="auto", type=TTASteps(), show_default=True,
              help=f"Test-time adaptation: 'auto' keeps a map of the trained weights that is at least "
                   f"{DEFAULTS.tta.confident} confident and adapts the last block for {DEFAULTS.tta.doubtful_steps} "
                   "steps where it is less, then writes the less distorted of the two maps (a partial A: adapts "
                   "where it is not placed on B; docs/tta.md); N: exactly N steps (0: none).")
@click.option("--partial/--full", "partial", default=None,
              help=f"A is a partial shape of B, or not, for every pair [default: detected per pair: an open A "
                   f"(a boundary loop at least {DEFAULTS.partial.min_boundary} times the square root of its "
                   f"area) with less than {DEFAULTS.partial.area_ratio:.0%} of B's area].")
@click.option("--write-ba", "both", is_flag=True,
              help="Also write the map B -> A: next to OUT with the suffix _ba (batch: <B>__<A> in OUT_DIR).")
@click.option("--fmap", type=click.Path(dir_okay=False),
              help="Save the k x k functional map C_ba (.npy or .txt); single pair only.")
@click.option("--coverage", "coverage_out", type=click.Path(dir_okay=False),
              help="Write the region of B that A covers: one 0/1 per vertex of B (.txt or .npy); single pair only.")
@click.option("--view", "view_page", type=click.Path(dir_okay=False),
              help="Also write an HTML page showing the match (see fmatch view); single pair only.")
@click.option("--json", "as_json", is_flag=True,
              help="Print a JSON summary on stdout: each stage's decisions and seconds (batch: of the whole batch).")
@click.option("--pairs", type=click.Path(dir_okay=False), help="Batch: file of 'A B' lines (paths or names).")
@click.option("--data", type=click.Path(file_okay=False), help="Batch: folder where pair names are looked up.")
@click.option("--out-dir", type=click.Path(file_okay=False), help="Batch: folder for <A>__<B>.txt maps.")
@click.option("--format", "fmt", type=click.Choice(["txt", "npy"]), default="txt", show_default=True,
              help="Batch: output file type.")
@click.option("--jobs", "-j", default=1, show_default=True, type=click.IntRange(1, 256), help="Batch: processes.")
@click.option("--shard", default=None, help="Batch: I/N, take every N-th pair starting at the I-th.")
@click.option("--config", type=click.Path(dir_okay=False),
              help="Settings file (TOML, [section] tables; see --print-config and docs/cli.md).")
@click.option("--set", "assignments", multiple=True, metavar="KEY=VALUE",
              help="One setting, e.g. --set refine.start=20 (repeatable; after --config).")
@click.option("--print-config", is_flag=True, help="Print the effective settings as TOML and exit.")
@_hidden_setting_options
@common_options()
def match(meshes, out, model, method, tta, partial, both, fmap, coverage_out, view_page, as_json, pairs, data,
          out_dir, fmt, jobs, shard, config, assignments, print_config, both_old, cache_dir, device, quiet, **expert):
    """Match mesh A to mesh B: write, for every vertex of A, its vertex on B."""
    import json
    import os

    import numpy as np
    import torch

    from .fmaps.confidence import low_confidence_warning
    from .io.map_files import check_writable, write_map, write_text_atomic
    from .matching.batch import batch_jobs, resolve_pairs, run_batch
    from .matching.batch import shard as take_shard
    from .matching.pipeline import Matcher
    from .settings import usage_conflicts
    from .train.trainer import select_device

    torch.set_num_threads(1)
    if both_old:
        _deprecated("--both", "--write-ba")
        both = True
    given = _given_options(click.get_current_context())
    # the hidden expert flags given (_hidden_setting_options): their parameter names are the options'
    flags = {"--" + name.replace("_", "-"): value for name, value in expert.items() if value is not None}
    settings, keys = match_settings(config, assignments, flags)
    if print_config:
        click.echo(settings.to_toml(comments=True), nl=False)
        return
    if method == "zoomout":
        network_only = [o for o in ("--model", "--tta") if o in given]
        if network_only:
            raise click.UsageError(f"{', '.join(network_only)}: not used by --method zoomout (no network)")
    for problem in usage_conflicts(settings, keys, method, tta):
        raise click.UsageError(problem)
    detection = sorted(keys & {"partial.area_ratio", "partial.min_boundary"})
    if partial is not None and detection:
        raise click.UsageError(f"{', '.join(detection)}: settings of the detection, which --partial/--full decide")
    batch_only = [o for o in ("--data", "--out-dir", "--format", "--jobs", "--shard") if o in given]
    if not pairs and batch_only:
        raise click.UsageError(f"{', '.join(batch_only)}: batch options, used only with --pairs")
    dev = str(select_device(device))
    kwargs = dict(model=model, method=method, tta=tta, device=dev, cache_dir=cache_dir, settings=settings)
    if pairs:
        if meshes or out:
            raise click.UsageError("give either A B -o OUT or --pairs with --out-dir")
        if view_page:
            raise click.UsageError("--view writes the page of one pair (for a batch: fmatch eval --view-dir)")
        if not out_dir:
            raise click.UsageError("--pairs needs --out-dir")
        if fmap or coverage_out:
            raise click.UsageError(f"{'--fmap' if fmap else '--coverage'} names one file: single pair only (not with --pairs)")
        import time

        t0 = time.perf_counter()
        todo = take_shard(resolve_pairs(pairs, data), shard)
        check_writable(out_dir, folder=True)
        jobs_ = batch_jobs(todo, out_dir, "." + fmt, both)
        _check_pose_keys(Matcher(**kwargs), keys)  # fail early on a bad model, before forking workers
        con = _console()
        con.print(f"{len(todo)} pairs, {len(todo) - len(jobs_)} already done, {len(jobs_)} to match")
        failed, low = [], settings.confidence.low
        with progress(quiet) as bar:
            task = bar.add_task("match", total=len(jobs_), info="")

            def done(r):
                idx, err, sec, conf = r
                if err:
                    failed.append((idx, err))
                elif conf < low:
                    doubtful.append((idx, conf))
                bar.update(task, advance=1, info=f"{sec:.1f} s" + (" [red]failed[/red]" if err else f", confidence {conf:.2f}"))

            doubtful = []
            run_batch(jobs_, kwargs, jobs, on_done=done, partial=partial)
        if doubtful and not quiet:
            click.echo(f"fmatch: warning: {len(doubtful)} of {len(jobs_)} maps have a low confidence (below "
                       f"{low}): " + ", ".join(f"pair {i + 1} ({c:.2f})" for i, c in sorted(doubtful)[:10])
                       + (" ..." if len(doubtful) > 10 else ""), err=True)
        for idx, err in sorted(failed):
            click.echo(f"fmatch: error: pair {idx + 1} ({todo[idx][0]} {todo[idx][1]}): {err}", err=True)
        if as_json:
            bad = {idx for idx, _ in failed}
            click.echo(json.dumps(dict(
                pairs=len(todo), already_done=len(todo) - len(jobs_), matched=len(jobs_) - len(failed),
                failed=[dict(a=todo[i][0], b=todo[i][1], error=e) for i, e in sorted(failed)],
                outputs=[p for j in jobs_ if j[0] not in bad for p in j[3:] if p],
                partial="detected" if partial is None else partial, seconds=round(time.perf_counter() - t0, 3)),
                indent=2))
        if failed:
            click.echo(f"fmatch: {len(failed)} of {len(jobs_)} pairs failed", err=True)
            sys.exit(5)
        return
    if len(meshes) != 2 or not out:
        raise click.UsageError("usage: fmatch match A B -o OUT (or --pairs FILE --out-dir DIR)")
    if os.path.splitext(out)[1].lower() not in (".txt", ".npy"):
        raise click.UsageError(f"-o {out}: use a .txt or .npy file")
    if view_page and os.path.splitext(view_page)[1].lower() not in (".html", ".htm"):
        raise click.UsageError(f"--view {view_page}: use an .html file")
    root, ext = os.path.splitext(out)
    if coverage_out and os.path.splitext(coverage_out)[1].lower() not in (".txt", ".npy"):
        raise click.UsageError(f"--coverage {coverage_out}: use a .txt or .npy file")
    for p in (out, root + "_ba" + ext if both else None, fmap, view_page, coverage_out):
        if p:
            check_writable(p)  # before the work, and so that no output is left without the others
    matcher = _check_pose_keys(Matcher(**kwargs), keys)
    with _console().status("matching", spinner="dots") if not quiet else _nullcontext():
        res = matcher.match(meshes[0], meshes[1], both=both or bool(view_page), partial=partial,
                            coverage=True if coverage_out else None)
    write_map(out, res.p2p_ab)
    written = [out]
    if coverage_out:
        write_map(coverage_out, res.coverage_b.astype(np.int64))
        written.append(coverage_out)
    if both:
        write_map(root + "_ba" + ext, res.p2p_ba)
        written.append(root + "_ba" + ext)
    if fmap:
        if fmap.lower().endswith(".txt"):
            write_text_atomic(fmap, "\n".join(" ".join(f"{x:.8g}" for x in row) for row in res.C_ba) + "\n")
        else:
            import io

            from .io.map_files import write_bytes_atomic

            buf = io.BytesIO()
            np.save(buf, res.C_ba.astype(np.float32), allow_pickle=False)
            write_bytes_atomic(fmap, buf.getvalue())
        written.append(fmap)
    if view_page:
        _match_view(view_page, meshes, res)
        written.append(view_page)
    summary = dict(a=meshes[0], b=meshes[1], outputs=written, seconds={k: round(v, 3) for k, v in res.seconds.items()},
                   **res.info)
    if as_json:
        click.echo(json.dumps(summary, indent=2))
    elif not quiet:
        tta_text = (f", TTA {res.info['tta_steps']} steps of {res.info['tta_scope']} ({res.info['tta_stop']})"
                    if res.info.get("tta_steps") else "")
        if res.info.get("tta_kept") == "trained":
            tta_text += ", the trained weights' map kept (less distorted)"
        placed = ", A placed on B rigidly" if res.info.get("rigid", {}).get("used") else \
            ", A's largest piece placed on B" if res.info.get("anchored", {}).get("used") else ""
        _console().print(f"wrote {', '.join(written)} ({res.info['vertices_a']} -> {res.info['vertices_b']} vertices, "
                         f"{res.seconds['total']:.2f} s{tta_text}{placed}, confidence {res.info['confidence']:.2f})")
    if not quiet and res.info["confidence"] < settings.confidence.low:
        click.echo(low_confidence_warning(res.info, settings.confidence.low), err=True)


def _check_pose_keys(matcher, keys):
    """The matcher, after refusing pose.* settings where no model it may use takes coordinates."""
    from .geometry.pose import uses_pose

    pose_keys = sorted(k for k in keys if k.startswith("pose."))
    if pose_keys and matcher.method == "network":
        models = list(matcher.models.values()) + list(matcher.partial_models.values())
        if not any(uses_pose(m) for m in models):
            raise click.UsageError(f"{', '.join(pose_keys)}: the model takes no coordinates (WKS input), "
                                   "so pose settings cannot take effect")
    return matcher


def _match_view(path, meshes, res):
    """The page of `fmatch match --view`: the map just computed (and B -> A where it was)."""
    from .evaluate import shape_stem
    from .io.mesh import load_mesh
    from .outputs.view import pair_page, write_page

    ma, mb = load_mesh(meshes[0]), load_mesh(meshes[1])
    write_page(path, pair_page(ma, mb, res.p2p_ab, res.p2p_ba, name_a=shape_stem(meshes[0]),
                               name_b=shape_stem(meshes[1])))


def _given_options(ctx) -> set:
    """The options given on the command line (not left at their defaults), as '--name'."""
    from click.core import ParameterSource

    return {p.opts[0] if p.opts[0].startswith("--") else p.opts[-1] for p in ctx.command.params
            if isinstance(p, click.Option) and ctx.get_parameter_source(p.name) == ParameterSource.COMMANDLINE}


class _nullcontext:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


@cli.command(name="eval")
@click.argument("inputs", nargs=-1, type=click.Path(), metavar="[A B CORR]")
@gt_options
@click.option("--data", type=click.Path(file_okay=False), help="Dataset mode: folder with off/<name>.off and corres/<name>.vts.")
@click.option("--pairs", type=click.Path(dir_okay=False), help="Dataset mode: file of 'nameA nameB' lines.")
@click.option("--pred-dir", type=click.Path(file_okay=False),
              help="Dataset mode: folder of maps named <nameA>__<nameB>.txt (or .npy).")
@click.option("--csv", "csv_path", type=click.Path(dir_okay=False), help="Write per-pair results as CSV.")
@click.option("--plot", type=click.Path(dir_okay=False), help="Write the PCK curve as a PNG.")
@click.option("--json", "as_json", is_flag=True, help="Print the results as JSON on stdout.")
@click.option("--view-dir", type=click.Path(file_okay=False),
              help="Dataset mode: write one HTML page per pair and index.html, the pairs sorted by error.")
@common_options(device=False, cache_of="exact geodesics (--geodesic exact)")
def eval_(inputs, gt_a, gt_b, gt_kind, geodesic, data, pairs, pred_dir, csv_path, plot, as_json, view_dir,
          cache_dir, quiet):
    """Mean geodesic error (x100, unit area), PCK and AUC of maps A -> B.

    \b
    fmatch eval A B CORR --gt-a A.vts --gt-b B.vts     (or --gt identity, or --gt-a A.baryc_gt)
    fmatch eval --data DIR --pairs PAIRS.txt --pred-dir PRED [--csv out.csv]
    """
    import json

    import numpy as np
    from rich.console import Console
    from rich.table import Table

    from . import evaluate as ev
    from .io.map_files import check_writable, read_map, read_pairs

    geo_cache = cache_dir if geodesic == "exact" else None   # Dijkstra is cheaper than its cache
    for p in (csv_path, plot):
        if p:
            check_writable(p)
    dataset = any(x is not None for x in (data, pairs, pred_dir))
    if view_dir:
        if not dataset:
            raise click.UsageError("--view-dir is for dataset mode (one pair: fmatch view A B CORR -o PAGE.html)")
        check_writable(view_dir, folder=True)
    if dataset:
        if inputs or gt_a or gt_b or gt_kind:
            raise click.UsageError("dataset mode (--data/--pairs/--pred-dir) takes no A B CORR or --gt options")
        if None in (data, pairs, pred_dir):
            raise click.UsageError("dataset mode needs all of --data, --pairs and --pred-dir")
        pair_list = read_pairs(pairs)
        with progress(quiet) as bar:
            task = bar.add_task("eval", total=len(pair_list), info="")
            results = ev.evaluate_dataset(data, pair_list, pred_dir, method=geodesic, cache_dir=geo_cache,
                                          on_pair=lambda r: bar.update(task, advance=1, info=f"{r.a} {r.b}"))
    else:
        if len(inputs) != 3:
            raise click.UsageError("give A B CORR (or --data/--pairs/--pred-dir for a dataset)")
        check_gt_options(gt_a, gt_b, gt_kind)
        from .io.mesh import load_mesh

        path_a, path_b, corr = inputs
        ma, mb = load_mesh(path_a), load_mesh(path_b)
        for w in ma.warnings + mb.warnings:
            _showwarning(w, None, None, None)
        p2p = read_map(corr, n_source=ma.n_original, n_target=mb.n_original, source_name=path_a)
        ga, gb = ev.load_ground_truth(ma, mb, gt_a, gt_b, identity=gt_kind == "identity")
        with progress(quiet or geodesic == "dijkstra") as bar:
            task = bar.add_task("geodesics", total=None, info="")
            geo = ev.mesh_geodesics(mb, geodesic, cache_dir=geo_cache,
                                    on_progress=lambda d, t: bar.update(task, completed=d, total=t))
            results = [ev.evaluate_pair(ma, mb, p2p, ga, gb, geo=geo, a_name=ev.shape_stem(path_a),
                                        b_name=ev.shape_stem(path_b))]
    summary = ev.summarise(results)
    if view_dir:
        _eval_view_dir(view_dir, data, results, pred_dir, quiet)
    if csv_path:
        ev.write_csv(csv_path, results)
    if plot and summary["n_evaluated"]:
        label = "all pairs" if dataset else f"{results[0].a} -> {results[0].b}"
        ev.plot_pck(plot, [(label, np.asarray(summary["pck"]["thresholds"]), np.asarray(summary["pck"]["values"]))],
                    title=f"PCK ({geodesic} geodesics)")
    failed = [r for r in results if not r.ok]
    if as_json:
        click.echo(json.dumps({"geodesic": geodesic, "summary": summary,
                               "pairs": [r.summary() for r in results]}, indent=1))
    else:
        table = Table("pairs", "mean error x100", "median x100", "AUC", title="fmatch eval" if dataset else None)
        if summary["n_evaluated"]:
            label = f"{summary['n_evaluated']}/{summary['n_pairs']}" if dataset else f"{results[0].a} -> {results[0].b}"
            table.add_row(label, f"{summary['mean_error_x100']:.2f}", f"{summary['median_error_x100']:.2f}",
                          f"{summary['auc']:.3f}")
        else:
            table.add_row(f"0/{summary['n_pairs']}", "-", "-", "-")
        Console().print(table)
    for r in failed[:10]:
        click.echo(f"fmatch: error: {r.a} -> {r.b}: {r.error}", err=True)
    if len(failed) > 10:
        click.echo(f"fmatch: error: ... and {len(failed) - 10} more failed pairs", err=True)
    if failed:
        sys.exit(5 if len(failed) < len(results) else 3)


def _eval_view_dir(view_dir, data, results, pred_dir, quiet):
    from .outputs.view import dataset_pages

    with progress(quiet) as bar:
        task = bar.add_task("pages", total=sum(r.ok for r in results), info="")
        index = dataset_pages(data, results, pred_dir, view_dir,
                              on_page=lambda r: bar.update(task, advance=1, info=f"{r.a} {r.b}"))
    if not quiet:
        click.echo(f"wrote {index}", err=True)


@cli.command(name="view")
@click.argument("path_a", metavar="A", type=click.Path())
@click.argument("path_b", metavar="B", type=click.Path())
@click.argument("corr", metavar="CORR", type=click.Path())
@click.option("-o", "--out", required=True, type=click.Path(dir_okay=False), help="Output page (.html).")
@click.option("--map-ba", type=click.Path(dir_okay=False),
              help="A map B -> A (one entry per vertex of B): clicking B then marks its match on A.")
@gt_options
@click.option("--max-vertices", default=None, type=click.IntRange(100),
              help="Shapes over this many vertices are decimated for display [default: 50000].")
@click.option("--error-max", default=None, type=click.FloatRange(min=0, min_open=True),
              help="Top of the heat map's colour bar (error x100) [default: 10].")
@click.option("--title", default=None, help="Page title [default: 'A -> B'].")
@common_options(cache=False, device=False)
def view_cmd(path_a, path_b, corr, out, map_ba, gt_a, gt_b, gt_kind, geodesic, max_vertices, error_max, title,
             quiet):
    """Write one HTML page showing the map A -> B (opens offline in a browser).

    Both shapes side by side with linked rotation, zoom and pan; B in the colours of
    fmatch transfer and A coloured through the map, or a checkerboard carried the
    same way; clicking a point of A marks its match on B. With ground truth
    (--gt-a/--gt-b or --gt identity, as fmatch eval takes them) a heat map of the
    geodesic error on A and its mean in the title.
    """
    from .outputs.view import DISPLAY_VERTICES, ERROR_MAX_X100, view_files

    if os.path.splitext(out)[1].lower() not in (".html", ".htm"):
        raise click.UsageError(f"-o {out}: use an .html file")
    check_gt_options(gt_a, gt_b, gt_kind, required=False)
    info = view_files(path_a, path_b, corr, out, map_ba=map_ba, gt_a=gt_a, gt_b=gt_b,
                      identity=gt_kind == "identity", geodesic=geodesic,
                      limit=max_vertices or DISPLAY_VERTICES, title=title,
                      vmax_x100=error_max or ERROR_MAX_X100)
    for w in info["warnings"]:
        _showwarning(w, None, None, None)
    click.echo(out)


@cli.command(name="transfer")
@click.argument("path_a", metavar="A", type=click.Path())
@click.argument("path_b", metavar="B", type=click.Path())
@click.argument("corr", metavar="CORR", type=click.Path())
@click.option("--out-dir", type=click.Path(file_okay=False), help="Output folder (created if needed)  [required].")
@click.option("-o", "--out", "out_old", type=click.Path(file_okay=False), hidden=True,
              help="Deprecated name of --out-dir.")
@click.option("--scalar", type=click.Path(dir_okay=False), help="One float per vertex of B (colormap) to transfer.")
@click.option("--labels", type=click.Path(dir_okay=False), help="One integer label per vertex of B to transfer.")
@click.option("--cmap", default="viridis", show_default=True, help="Matplotlib colormap for --scalar.")
@click.option("--png", is_flag=True, help="Also write pair.png, a render of A and B side by side.")
@common_options(cache=False, device=False)
def transfer_cmd(path_a, path_b, corr, out_dir, out_old, scalar, labels, cmap, png, quiet):
    """Colour B and carry its colours to A through the map A -> B (coloured PLYs, optional PNG).

    Writes OUT_DIR/b_<B>.ply (reference colours, or --scalar/--labels) and
    OUT_DIR/a_<A>.ply (vertex i of A takes the colour of vertex CORR[i] of B).
    Reads no spectra and runs no network: no --cache-dir or --device.
    """
    from .io.map_files import check_writable
    from .outputs.transfer import transfer as run_transfer

    if out_old is not None:
        if out_dir is not None:
            raise click.UsageError("give --out-dir only (-o/--out is its deprecated name)")
        _deprecated("-o/--out (a folder here, a file in the other commands)", "--out-dir")
        out_dir = out_old
    if out_dir is None:
        raise click.UsageError("Missing option '--out-dir'.")
    if scalar and labels:
        raise click.UsageError("--scalar and --labels exclude each other")
    import matplotlib

    if cmap not in matplotlib.colormaps:
        raise click.BadParameter(f"unknown colormap '{cmap}'", param_hint="--cmap")
    check_writable(out_dir, folder=True)
    for p in run_transfer(path_a, path_b, corr, out_dir, scalar_path=scalar, labels_path=labels, png=png, cmap=cmap):
        click.echo(p)


def main(argv=None):
    """Console-script entry point: turns FmatchError into a one-line message."""
    from .memory import reuse_freed_blocks

    warnings.showwarning = _showwarning
    reuse_freed_blocks()
    try:
        cli.main(args=argv, prog_name="fmatch", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("fmatch: interrupted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except FmatchError as exc:
        click.echo(f"fmatch: error: {exc}", err=True)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        click.echo("fmatch: interrupted", err=True)
        sys.exit(130)
    except SystemExit:
        raise
    except Exception as exc:  # a bug: still one line (FMATCH_DEBUG=1 shows the traceback)
        if os.environ.get("FMATCH_DEBUG"):
            raise
        msg = (str(exc).splitlines() or [""])[0][:200]
        click.echo(f"fmatch: error: internal error ({type(exc).__name__}: {msg}); "
                   "rerun with FMATCH_DEBUG=1 for the traceback", err=True)
        sys.exit(1)
    sys.exit(0)


if __name__ == "__main__":
    main()
