"""The `fmatch` command line: parse options, call one function, print the result.

Exit codes: 0 ok, 1 internal error, 2 usage error, 3 bad input, 4 bad checkpoint,
5 some items of a batch failed, 130 interrupted.
"""
from __future__ import annotations

import functools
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

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeRemainingColumn(), TextColumn("{task.fields[info]}"),
                    console=_console(), disable=quiet, transient=False)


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
    """Compute and cache the spectral data of meshes (files or folders)."""
    from rich.table import Table

    from .mesh import find_meshes
    from .preprocess import preprocess_files

    files = find_meshes(paths)
    if not files:
        raise FmatchError("no mesh files found in " + ", ".join(paths))
    with progress(quiet) as bar:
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
            table.add_row(r["path"], "-", "-", f"{r['seconds']:.2f}", "[red]error[/red]")
        else:
            table.add_row(r["path"], str(r["vertices"]), str(r["faces"]), f"{r['seconds']:.2f}",
                          "hit" if r["hit"] else "computed")
    _console().print(table)
    for r in failed:
        click.echo(f"fmatch: error: {r['error']}", err=True)
    if failed:
        if len(files) == 1:
            sys.exit(failed[0].get("code", 3))
        sys.exit(5 if len(failed) < len(files) else 3)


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
    sys.exit(0)


if __name__ == "__main__":
    main()
