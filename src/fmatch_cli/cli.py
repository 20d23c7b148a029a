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

_state = {"quiet": False}


def _console():
    from rich.console import Console

    return Console(stderr=True, quiet=_state["quiet"])


def _showwarning(message, category, filename, lineno, file=None, line=None):
    if not _state["quiet"]:
        click.echo(f"fmatch: warning: {message}", err=True)


def common_options(f):
    """--cache-dir, --device, --quiet, shared by the subcommands."""

    @click.option("--cache-dir", type=click.Path(file_okay=False), default=None,
                  help="Spectral cache folder [default: $FMATCH_CACHE or ~/.cache/fmatch].")
    @click.option("--no-cache", is_flag=True, help="Do not read or write the spectral cache.")
    @click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True,
                  help="Where the network runs.")
    @click.option("--quiet", "-q", is_flag=True, help="No progress bars or warnings.")
    @functools.wraps(f)
    def wrapper(*args, cache_dir, no_cache, device, quiet, **kw):
        from .cache import default_cache_dir

        _state["quiet"] = quiet
        cache = None if no_cache else (cache_dir or default_cache_dir())
        return f(*args, cache_dir=cache, device=device, quiet=quiet, **kw)

    return wrapper


def progress(quiet):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    con = _console()
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeRemainingColumn(), TextColumn("{task.fields[info]}"),
                    console=con, disable=quiet or not con.is_terminal, transient=False)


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
@common_options
def preprocess(paths, k, jobs, cache_dir, device, quiet):
    """Compute and cache the spectral data of meshes (files or folders).

    The result table goes to stdout; progress (on a terminal), warnings and one
    error line per failed file go to stderr. Exit 3 when every file is bad input,
    5 when only some failed.
    """
    from rich.console import Console
    from rich.table import Table

    from .mesh import find_meshes
    from .preprocess import preprocess_files

    files = find_meshes(paths)
    if not files:
        raise FmatchError("no mesh files found in " + ", ".join(paths))
    with progress(quiet or not sys.stderr.isatty()) as bar:
        task = bar.add_task("preprocess", total=len(files), info="")

        def done(row):
            bar.update(task, advance=1, info=row["path"].split("/")[-1])

        rows = preprocess_files(files, k=k, cache_dir=cache_dir, jobs=jobs, on_done=done)
    table = Table("mesh", "vertices", "faces", "seconds", "cache")
    failed = []
    for r in rows:
        for w in r["warnings"]:
            _showwarning(w, None, None, None)
        if r["error"]:
            failed.append(r)
            table.add_row(r["path"], "-", "-", f"{r['seconds']:.2f}", "error")
        else:
            table.add_row(r["path"], str(r["vertices"]), str(r["faces"]), f"{r['seconds']:.2f}",
                          "hit" if r["hit"] else "computed")
    if not quiet:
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
@click.option("--data", required=True, type=click.Path(), help="Folder of training meshes (or a dataset with off/).")
@click.option("--split", type=click.Path(), default=None, help="File listing the shape names to train on.")
@click.option("--steps", default=5000, show_default=True, type=click.IntRange(1), help="Training steps (pairs).")
@click.option("--out", "out", default="fmatch_model.pt", show_default=True, type=click.Path(), help="Checkpoint file.")
@click.option("--resume", is_flag=True, help="Continue exactly from --out.")
@click.option("--init", "init", type=click.Path(dir_okay=False), default=None,
              help="Start from this checkpoint's weights (fresh optimiser and schedule; ignored by --resume "
                   "once --out exists).")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--input", "input_type", type=click.Choice(["wks", "xyz"]), default="wks", show_default=True)
@click.option("--k", "k", default=200, show_default=True, type=click.IntRange(8, 2000))
@click.option("--lr", default=1e-3, show_default=True, type=float)
@click.option("--sample", default=1000, show_default=True, type=click.IntRange(16),
              help="Vertices per shape on which the soft maps are formed.")
@click.option("--w-bij", default=1.0, show_default=True, type=float)
@click.option("--w-orth", default=1.0, show_default=True, type=float)
@click.option("--w-couple", default=1.0, show_default=True, type=float)
@click.option("--w-contrast", default=10.0, show_default=True, type=float)
@click.option("--w-dirichlet", default=0.0, show_default=True, type=float,
              help="Dirichlet smoothness of the soft map (URSSM uses it for non-isometric data).")
@click.option("--checkpoint-every", default=300.0, show_default=True, type=float, help="Seconds between checkpoints.")
@click.option("--val-pairs", type=click.Path(dir_okay=False), default=None,
              help="'A B' shape names with ground truth in DATA/corres/*.vts: report their error while training and keep the best checkpoint as OUT.best.pt.")
@click.option("--val-every", default=500, show_default=True, type=click.IntRange(1), help="Steps between validations.")
@common_options
def train(data, split, steps, out, resume, init, seed, input_type, k, lr, sample, w_bij, w_orth, w_couple,
          w_contrast, w_dirichlet, checkpoint_every, val_pairs, val_every, cache_dir, device, quiet):
    """Train the matcher without supervision on random pairs of shapes."""
    import os

    import torch

    from .train import Trainer, TrainConfig, Validator, select_device, training_files, validation_pairs

    torch.set_num_threads(1)
    from .io_maps import check_writable

    check_writable(out)  # before the training, not after it
    files = training_files(data, split)
    cfg = TrainConfig(steps=steps, lr=lr, k=k, sample=sample, input_type=input_type, seed=seed,
                      weights=dict(bij=w_bij, orth=w_orth, couple=w_couple, contrast=w_contrast,
                                   dirichlet=w_dirichlet),
                      checkpoint_every=checkpoint_every)
    con = _console()
    con.print(f"training on {len(files)} shapes, {steps} steps -> {out}")
    with progress(quiet) as bar:
        task = bar.add_task("train", total=steps, info="")
        t0 = [None]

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

        dev = select_device(device)
        validator = None
        if val_pairs:
            root = data if os.path.isdir(os.path.join(data, "corres")) else os.path.dirname(data.rstrip("/"))
            validator = Validator(validation_pairs(root, val_pairs), k, cache_dir, dev)
        trainer = Trainer(files, cfg, out, cache_dir=cache_dir, device=dev, resume=resume,
                          on_step=on_step, log=con.print, validator=validator, val_every=val_every,
                          init=init)
        bar.update(task, completed=trainer.step)
        stats = trainer.run()
    learned = trainer.model.learned()
    con.print(f"saved {out} at step {trainer.step}: lambda {learned['lambda_']:.2f}, gamma {learned['gamma']:.3f}"
              + (f", last loss {stats['loss']:.3f}" if stats else ""))


@cli.command()
@click.argument("meshes", nargs=-1, type=click.Path(), metavar="[A B]")
@click.option("-o", "--out", type=click.Path(dir_okay=False), help="Output map A -> B (.txt or .npy).")
@click.option("--model", default=None, help="Shipped model name (faust, smal) or a checkpoint file [default: faust].")
@click.option("--method", type=click.Choice(["network", "zoomout"]), default="network", show_default=True,
              help="zoomout: the axiomatic WKS + ZoomOut baseline, no trained model.")
@click.option("--tta", default=None, type=click.IntRange(0), help="Test-time adaptation steps [default: 30].")
@click.option("--tta-scope", type=click.Choice(["head", "last", "all"]), default="last", show_default=True,
              help="Weights TTA adapts: the last block, output layer and solver (head), the output layer "
                   "and solver (last), or all.")
@click.option("--refine", default=40, show_default=True, type=click.IntRange(0),
              help="ZoomOut refinement of the network's feature map, from this many eigenfunctions to k "
                   "(0: the plain feature nearest neighbours).")
@click.option("--feature-weight", default=6.0, show_default=True, type=click.FloatRange(0),
              help="Weight of the network features (32 principal axes) joined to the spectral embedding "
                   "in the refinement's searches (0: plain ZoomOut).")
@click.option("--one-way", is_flag=True,
              help="Refine the map A -> B alone (faster; by default A -> B and B -> A are refined together, "
                   "except for a partial A or a shape over 20000 vertices).")
@click.option("--nearest", is_flag=True,
              help="End the both-ways refinement with nearest neighbours instead of the transport plan "
                   "(faster; see README, 'How it works').")
@click.option("--both", is_flag=True, help="Also write B -> A (next to OUT, suffix _ba).")
@click.option("--fmap", type=click.Path(dir_okay=False), help="Save the k x k functional map C_ba (.npy or .txt).")
@click.option("--partial/--full", "partial", default=None,
              help="A is a partial shape of B [default: detected: an open A with less than 90% of B's area].")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary on stdout.")
@click.option("--pairs", type=click.Path(dir_okay=False), help="Batch: file of 'A B' lines (paths or names).")
@click.option("--data", type=click.Path(file_okay=False), help="Batch: folder where pair names are looked up.")
@click.option("--out-dir", type=click.Path(file_okay=False), help="Batch: folder for <A>__<B>.txt maps.")
@click.option("--format", "fmt", type=click.Choice(["txt", "npy"]), default="txt", show_default=True,
              help="Batch: output file type.")
@click.option("--jobs", "-j", default=1, show_default=True, type=click.IntRange(1, 256), help="Batch: processes.")
@click.option("--shard", default=None, help="Batch: I/N, take every N-th pair starting at the I-th.")
@common_options
def match(meshes, out, model, method, tta, tta_scope, refine, feature_weight, one_way, nearest, both, fmap, partial, as_json, pairs, data, out_dir, fmt, jobs, shard,
          cache_dir, device, quiet):
    """Match mesh A to mesh B: write, for every vertex of A, its vertex on B."""
    import json
    import os

    import numpy as np
    import torch

    from .confidence import LOW_CONFIDENCE, low_confidence_warning
    from .io_maps import check_writable, write_map, write_text_atomic
    from .match import Matcher, batch_jobs, resolve_pairs, run_batch
    from .match import shard as take_shard
    from .train import select_device

    torch.set_num_threads(1)
    dev = str(select_device(device))
    kwargs = dict(model=model, method=method, tta=tta, device=dev, cache_dir=cache_dir, tta_scope=tta_scope,
                  refine=refine, feature_weight=feature_weight, bijective=not one_way, sinkhorn=not nearest)
    if pairs:
        if meshes or out:
            raise click.UsageError("give either A B -o OUT or --pairs with --out-dir")
        if not out_dir:
            raise click.UsageError("--pairs needs --out-dir")
        todo = take_shard(resolve_pairs(pairs, data), shard)
        check_writable(out_dir, folder=True)
        jobs_ = batch_jobs(todo, out_dir, "." + fmt, both)
        Matcher(**kwargs)  # fail early on a bad model, before forking workers
        con = _console()
        con.print(f"{len(todo)} pairs, {len(todo) - len(jobs_)} already done, {len(jobs_)} to match")
        failed = []
        with progress(quiet) as bar:
            task = bar.add_task("match", total=len(jobs_), info="")

            def done(r):
                idx, err, sec, conf = r
                if err:
                    failed.append((idx, err))
                elif conf < LOW_CONFIDENCE:
                    doubtful.append((idx, conf))
                bar.update(task, advance=1, info=f"{sec:.1f} s" + (" [red]failed[/red]" if err else f", confidence {conf:.2f}"))

            doubtful = []
            run_batch(jobs_, kwargs, jobs, on_done=done)
        if doubtful and not quiet:
            click.echo(f"fmatch: warning: {len(doubtful)} of {len(jobs_)} maps have a low confidence (below "
                       f"{LOW_CONFIDENCE}): " + ", ".join(f"pair {i + 1} ({c:.2f})" for i, c in sorted(doubtful)[:10])
                       + (" ..." if len(doubtful) > 10 else ""), err=True)
        for idx, err in sorted(failed):
            click.echo(f"fmatch: error: pair {idx + 1} ({todo[idx][0]} {todo[idx][1]}): {err}", err=True)
        if failed:
            click.echo(f"fmatch: {len(failed)} of {len(jobs_)} pairs failed", err=True)
            sys.exit(5)
        return
    if len(meshes) != 2 or not out:
        raise click.UsageError("usage: fmatch match A B -o OUT (or --pairs FILE --out-dir DIR)")
    if os.path.splitext(out)[1].lower() not in (".txt", ".npy"):
        raise click.UsageError(f"-o {out}: use a .txt or .npy file")
    root, ext = os.path.splitext(out)
    for p in (out, root + "_ba" + ext if both else None, fmap):
        if p:
            check_writable(p)  # before the work, and so that no output is left without the others
    matcher = Matcher(**kwargs)
    with _console().status("matching", spinner="dots") if not quiet else _nullcontext():
        res = matcher.match(meshes[0], meshes[1], both=both, partial=partial)
    write_map(out, res.p2p_ab)
    written = [out]
    if both:
        root, ext = os.path.splitext(out)
        write_map(root + "_ba" + ext, res.p2p_ba)
        written.append(root + "_ba" + ext)
    if fmap:
        if fmap.lower().endswith(".txt"):
            write_text_atomic(fmap, "\n".join(" ".join(f"{x:.8g}" for x in row) for row in res.C_ba) + "\n")
        else:
            import io

            from .io_maps import write_bytes_atomic

            buf = io.BytesIO()
            np.save(buf, res.C_ba.astype(np.float32), allow_pickle=False)
            write_bytes_atomic(fmap, buf.getvalue())
        written.append(fmap)
    summary = dict(a=meshes[0], b=meshes[1], outputs=written, seconds={k: round(v, 3) for k, v in res.seconds.items()},
                   **res.info)
    if as_json:
        click.echo(json.dumps(summary, indent=2))
    elif not quiet:
        _console().print(f"wrote {', '.join(written)} ({res.info['vertices_a']} -> {res.info['vertices_b']} vertices, "
                         f"{res.seconds['total']:.2f} s, confidence {res.info['confidence']:.2f})")
    if not quiet and res.info["confidence"] < LOW_CONFIDENCE:
        click.echo(low_confidence_warning(res.info), err=True)


class _nullcontext:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


@cli.command(name="eval")
@click.argument("inputs", nargs=-1, type=click.Path(), metavar="[A B CORR]")
@click.option("--gt-a", type=click.Path(dir_okay=False),
              help="Ground truth on A: vertex list (.vts 1-based, .txt/.npy 0-based) or SHREC'16 .baryc_gt.")
@click.option("--gt-b", type=click.Path(dir_okay=False), help="Ground truth on B: vertex list (line k <-> line k of --gt-a).")
@click.option("--gt", "gt_kind", type=click.Choice(["identity"]), default=None,
              help="'identity': vertex i of A corresponds to vertex i of B (same vertex order).")
@click.option("--geodesic", type=click.Choice(["dijkstra", "exact"]), default="dijkstra", show_default=True,
              help="Edge-graph Dijkstra (literature standard) or exact polyhedral geodesics (slow, cached).")
@click.option("--data", type=click.Path(file_okay=False), help="Dataset mode: folder with off/<name>.off and corres/<name>.vts.")
@click.option("--pairs", type=click.Path(dir_okay=False), help="Dataset mode: file of 'nameA nameB' lines.")
@click.option("--pred-dir", type=click.Path(file_okay=False),
              help="Dataset mode: folder of maps named <nameA>__<nameB>.txt (or .npy).")
@click.option("--csv", "csv_path", type=click.Path(dir_okay=False), help="Write per-pair results as CSV.")
@click.option("--plot", type=click.Path(dir_okay=False), help="Write the PCK curve as a PNG.")
@click.option("--json", "as_json", is_flag=True, help="Print the results as JSON on stdout.")
@common_options
def eval_(inputs, gt_a, gt_b, gt_kind, geodesic, data, pairs, pred_dir, csv_path, plot, as_json,
          cache_dir, device, quiet):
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
    from .io_maps import check_writable, read_map, read_pairs

    geo_cache = cache_dir if geodesic == "exact" else None   # Dijkstra is cheaper than its cache
    for p in (csv_path, plot):
        if p:
            check_writable(p)
    dataset = any(x is not None for x in (data, pairs, pred_dir))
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
        if gt_kind and (gt_a or gt_b):
            raise click.UsageError("--gt identity excludes --gt-a/--gt-b")
        if not gt_kind and not gt_a:
            raise click.UsageError("ground truth needed: --gt-a/--gt-b, or --gt identity")
        if gt_a and str(gt_a).lower().endswith(".baryc_gt") and gt_b:
            raise click.UsageError("--gt-b is not used with a .baryc_gt ground truth on A")
        if gt_a and not str(gt_a).lower().endswith(".baryc_gt") and not gt_b:
            raise click.UsageError("--gt-b is needed with a vertex list on A")
        from .mesh import load_mesh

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


@cli.command(name="transfer")
@click.argument("path_a", metavar="A", type=click.Path())
@click.argument("path_b", metavar="B", type=click.Path())
@click.argument("corr", metavar="CORR", type=click.Path())
@click.option("--out-dir", "-o", required=True, type=click.Path(file_okay=False), help="Output folder.")
@click.option("--scalar", type=click.Path(dir_okay=False), help="One float per vertex of B (colormap) to transfer.")
@click.option("--labels", type=click.Path(dir_okay=False), help="One integer label per vertex of B to transfer.")
@click.option("--cmap", default="viridis", show_default=True, help="Matplotlib colormap for --scalar.")
@click.option("--png", is_flag=True, help="Also write pair.png, a render of A and B side by side.")
@click.option("--quiet", "-q", is_flag=True, help="No warnings.")
def transfer_cmd(path_a, path_b, corr, out_dir, scalar, labels, cmap, png, quiet):
    """Colour B and carry its colours to A through the map A -> B (coloured PLYs, optional PNG).

    Writes OUT_DIR/b_<B>.ply (reference colours, or --scalar/--labels) and
    OUT_DIR/a_<A>.ply (vertex i of A takes the colour of vertex CORR[i] of B).
    """
    from .io_maps import check_writable
    from .transfer import transfer as run_transfer

    _state["quiet"] = quiet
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
    warnings.showwarning = _showwarning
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
