"""Errors that the CLI turns into one-line messages and fixed exit codes.

Exit codes: 0 ok, 1 internal error, 2 usage error (click), 3 bad input
(meshes, correspondence files, ground truth), 4 bad checkpoint / model,
5 some items of a batch failed.
"""

import contextlib

EXIT_BAD_INPUT = 3
EXIT_BAD_CHECKPOINT = 4
EXIT_BATCH_FAILED = 5


class FmatchError(Exception):
    """A user-facing error: the message is printed as one line."""

    exit_code = EXIT_BAD_INPUT


class UsageError(FmatchError):
    """Options or settings that cannot take effect together (exit 2, as click's usage errors)."""

    exit_code = 2


class InputError(FmatchError):
    """Bad input data: a mesh, map or ground-truth file."""

    exit_code = EXIT_BAD_INPUT


class CheckpointError(FmatchError):
    """A file that is not an fmatch checkpoint, or one of another format version."""

    exit_code = EXIT_BAD_CHECKPOINT


class TrainingFailed(FmatchError):
    """A process of a multi-process training run died or failed."""

    exit_code = 1


@contextlib.contextmanager
def reading(path, kind: str = "file"):
    """Turn the OSError of opening or reading ``path`` into a one-line InputError."""
    try:
        yield
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, not a {kind}") from None
    except PermissionError:
        raise InputError(f"{path}: cannot read file (permission denied)") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read file ({exc.strerror or type(exc).__name__})") from None
