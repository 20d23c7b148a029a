"""Reading and writing correspondence files and ground truth, with validation.

Every problem with a file is an `InputError` whose message is one line naming the
file (and the line where it helps); nothing here leaves a partial file behind:
writes go to a temporary file in the target folder and are renamed.

Formats
-------
map (A -> B), one entry per vertex of A, 0-based vertex of B:
    ``.txt``  one integer per line (blank lines and ``#`` comments ignored)
    ``.npy``  1-D integer array (loaded with ``allow_pickle=False``)
ground truth, a list of vertex indices; line k of A's list and line k of B's
list are corresponding vertices:
    ``.vts``  1-based (as the benchmarks ship them)
    ``.txt``, ``.npy``  0-based
``.baryc_gt`` (SHREC'16 partial shapes): per vertex of the partial shape,
    ``face w1 w2 w3`` with a 1-based face of the full shape.
Predictions of a dataset run are named ``<nameA>__<nameB>.txt`` (or ``.npy``):
see `pair_output_name`.
"""
from __future__ import annotations

import contextlib
import io
import os
import tempfile

import numpy as np

from ..errors import InputError, reading

MAP_EXTENSIONS = (".txt", ".npy")
GT_EXTENSIONS = (".vts", ".txt", ".npy")
PAIR_SEPARATOR = "__"


# ----------------------------------------------------------------------------- naming


def pair_output_name(a: str, b: str, ext: str = ".txt") -> str:
    """File name of the map A -> B in a predictions folder: ``<a>__<b><ext>``.

    ``a`` and ``b`` are shape names (file stems, e.g. ``tr_reg_080``); a path or a
    mesh extension is stripped, so ``pair_output_name("off/x.off", "y")`` is
    ``x__y.txt``. ``ext`` may be given with or without the dot.
    """
    def stem(s):
        s = os.path.basename(os.fspath(s))
        root, e = os.path.splitext(s)
        return root if e.lower() in (".off", ".obj", ".ply", ".stl", ".glb", ".gltf") else s

    ext = ext if ext.startswith(".") else "." + ext
    return f"{stem(a)}{PAIR_SEPARATOR}{stem(b)}{ext}"


def find_prediction(pred_dir: str, a: str, b: str):
    """Path of the prediction A -> B in ``pred_dir`` (``.txt`` first, then ``.npy``), or None."""
    for ext in MAP_EXTENSIONS:
        p = os.path.join(pred_dir, pair_output_name(a, b, ext))
        if os.path.isfile(p):
            return p
    return None


# ----------------------------------------------------------------------------- atomic writes


def write_error(path, exc: OSError) -> InputError:
    """The one-line error for an output that cannot be written."""
    why = exc.strerror or type(exc).__name__
    if isinstance(exc, (FileExistsError, NotADirectoryError)):
        why = f"{exc.filename or 'a parent'} is a file, not a folder"
    elif exc.filename and os.path.abspath(exc.filename) != os.path.abspath(path):
        why += f": {exc.filename}"
    return InputError(f"{path}: cannot write output ({why})")


def check_writable(path, folder: bool = False) -> None:
    """Fail early, before any work, if ``path`` (a file, or with ``folder`` a folder) cannot be
    created: its nearest existing ancestor must be a writable folder. Creates nothing."""
    path = os.fspath(path)
    target = os.path.abspath(path)
    if not folder and os.path.isdir(target):
        raise InputError(f"{path}: cannot write output (is a directory)")
    if folder and os.path.exists(target) and not os.path.isdir(target):
        raise InputError(f"{path}: cannot write output ({path} is a file, not a folder)")
    p = target if folder else os.path.dirname(target)
    while not os.path.exists(p):
        p = os.path.dirname(p)
    if not os.path.isdir(p):
        raise InputError(f"{path}: cannot write output ({p} is a file, not a folder)")
    if not os.access(p, os.W_OK | os.X_OK):
        raise InputError(f"{path}: cannot write output (folder {p} is not writable)")


@contextlib.contextmanager
def atomic_output(path, suffix: str | None = None):
    """Yield a temporary file path beside ``path``; when the block succeeds it is renamed to
    ``path`` (permissions as the umask gives), otherwise removed. An OSError (unwritable or
    impossible location, full disk) becomes a one-line InputError."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    suffix = os.path.splitext(path)[1] if suffix is None else suffix
    try:
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=folder)
        os.close(fd)
    except OSError as exc:
        raise write_error(path, exc) from None
    try:
        yield tmp
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise write_error(path, exc) from None
        raise


def write_bytes_atomic(path: str, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and rename."""
    with atomic_output(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)


def write_text_atomic(path: str, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def write_map(path: str, p2p) -> None:
    """Write a map as ``.txt`` (one integer per line) or ``.npy`` (int64), atomically."""
    path = os.fspath(path)
    p2p = np.asarray(p2p)
    if p2p.ndim != 1 or (p2p.size and p2p.dtype.kind not in "iu"):
        raise ValueError("a map is a 1-D integer array")
    ext = os.path.splitext(path)[1].lower()
    if ext == ".npy":
        buf = io.BytesIO()
        np.save(buf, p2p.astype(np.int64), allow_pickle=False)
        write_bytes_atomic(path, buf.getvalue())
    elif ext == ".txt":
        write_text_atomic(path, "".join(f"{int(i)}\n" for i in p2p))
    else:
        raise InputError(f"{path}: unsupported map file type '{ext}' (use .txt or .npy)")


# ----------------------------------------------------------------------------- parsing helpers


def _fail(path, msg):
    raise InputError(f"{path}: {msg}")


def read_text(path, kind: str = "file", binary: str = "binary data in a text file (a .npy file needs the "
              ".npy extension)", nonempty: bool = False) -> str:
    """The text of a file (UTF-8, bad bytes replaced); a one-line InputError when it cannot be
    read, holds NUL bytes (message `binary`) or, with nonempty, holds only white space."""
    with reading(path, kind):
        with open(path, "rb") as fh:
            data = fh.read()
    if nonempty and not data.strip():
        _fail(path, "file is empty")
    if b"\x00" in data:
        _fail(path, binary)
    return data.decode("utf-8", errors="replace")


def _rows(path, text, ncols, what):
    """Tokens of the non-empty lines (comments stripped) and their 1-based line numbers."""
    toks, lines = [], []
    for no, ln in enumerate(text.splitlines(), 1):
        i = ln.find("#")
        s = (ln if i < 0 else ln[:i]).split()
        if not s:
            continue
        if len(s) != ncols:
            _fail(path, f"line {no}: expected {'one value' if ncols == 1 else f'{ncols} values'} "
                        f"per line, found {len(s)}")
        toks.append(s if ncols > 1 else s[0])
        lines.append(no)
    if not toks:
        _fail(path, f"no {what} in file (empty)")
    return toks, lines


def _to_float(path, toks, lines):
    try:
        return np.array(toks, dtype=np.float64)
    except ValueError:
        pass
    for t, no in zip(toks, lines):
        for x in (t if isinstance(t, list) else [t]):
            try:
                float(x)
            except ValueError:
                _fail(path, f"line {no}: not a number ('{x[:20]}')")
    _fail(path, "not a number")  # pragma: no cover


def _check_finite(path, arr, where):
    bad = ~np.isfinite(arr)
    if bad.any():
        k = int(np.flatnonzero(bad.reshape(len(arr), -1).any(axis=1))[0])
        _fail(path, f"{where(k)}: NaN or infinite value")


def _check_integral(path, arr, where, what="index"):
    nonint = (arr != np.round(arr)) | (np.abs(arr) > 2.0 ** 53)
    if nonint.any():
        k = int(np.flatnonzero(nonint.reshape(len(arr), -1).any(axis=1))[0])
        _fail(path, f"{where(k)}: non-integer {what} ({arr.reshape(len(arr), -1)[k][0]:g})")
    return arr.astype(np.int64)


def _check_npy_size(path):
    """Refuse a header announcing more data than the file holds, before numpy allocates it."""
    fmt = np.lib.format
    try:
        with open(path, "rb") as fh:
            version = fmt.read_magic(fh)
            if version == (1, 0):
                shape, _, dtype = fmt.read_array_header_1_0(fh)
            elif version == (2, 0):
                shape, _, dtype = fmt.read_array_header_2_0(fh)
            else:
                return
            start = fh.tell()
    except Exception as exc:  # numpy's header parser raises ValueError, SyntaxError, TokenError...
        _fail(path, f"not a valid .npy file (corrupt header: {type(exc).__name__})")
    if dtype.hasobject:
        return
    need = int(np.prod(shape, dtype=object)) * dtype.itemsize
    have = os.path.getsize(path) - start
    if need > have:
        _fail(path, f"truncated .npy file (header announces shape {tuple(shape)} of {dtype}, "
                    f"{need} bytes, but the file holds {have})")


def _load_npy(path):
    with reading(path):
        with open(path, "rb") as fh:
            magic = fh.read(6)
    if magic != b"\x93NUMPY":
        _fail(path, "not a valid .npy file (no NumPy header)")
    _check_npy_size(path)
    try:
        arr = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        _fail(path, "no such file")
    except IsADirectoryError:
        _fail(path, "is a directory, not a file")
    except ValueError as exc:
        if "pickle" in str(exc).lower():
            _fail(path, "holds Python objects (pickled data is not loaded); save a plain numeric array")
        _fail(path, f"not a valid .npy file ({str(exc)[:80]})")
    except (OSError, EOFError) as exc:
        _fail(path, f"not a valid .npy file ({type(exc).__name__})")
    if not isinstance(arr, np.ndarray):
        _fail(path, "not a .npy array (an .npz archive?)")
    if arr.ndim == 2 and 1 in arr.shape:
        arr = arr.reshape(-1)
    if arr.ndim != 1:
        _fail(path, f"expected a 1-D array, got shape {tuple(arr.shape)}")
    if arr.size == 0:
        _fail(path, "array is empty")
    return arr


def _read_column(path, what, integer):
    """One value per entry from .npy or text; returns (values, where(k) -> location string)."""
    path = os.fspath(path)
    if path.lower().endswith(".npy"):
        arr = _load_npy(path)

        def where(k):
            return f"entry {k}"

        if arr.dtype.kind in "iu":
            return arr.astype(np.int64) if integer else arr.astype(np.float64), where
        if arr.dtype.kind != "f":
            _fail(path, f"expected numbers, got dtype {arr.dtype}")
        arr = arr.astype(np.float64)
    else:
        toks, lines = _rows(path, read_text(path), 1, what)
        arr = _to_float(path, toks, lines)

        def where(k):
            return f"line {lines[k]}"

    _check_finite(path, arr, where)
    if integer:
        arr = _check_integral(path, arr, where)
    return arr, where


def _check_length(path, arr, n, what, of):
    if n is not None and len(arr) != n:
        _fail(path, f"{what} has {len(arr)} entries but {of} has {n} vertices")


def _check_range(path, arr, n, where):
    if n is None:
        bad = arr < 0
    else:
        bad = (arr < 0) | (arr >= n)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        rng = f"[0, {n - 1}]" if n is not None else ">= 0"
        _fail(path, f"{where(k)}: index {arr[k]} out of range (must be in {rng})")


# ----------------------------------------------------------------------------- maps


def read_map(path, n_source: int | None = None, n_target: int | None = None,
             source_name: str = "the source mesh") -> np.ndarray:
    """Read a map A -> B (0-based ints, one per vertex of A) and validate it.

    n_source: vertices of A (the map's required length); n_target: vertices of B
    (indices must lie in [0, n_target)). Raises InputError with one line.
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in MAP_EXTENSIONS:
        _fail(path, f"unsupported map file type '{ext or '(none)'}' (use .txt or .npy)")
    arr, where = _read_column(path, "map entries", integer=True)
    if n_source is not None and len(arr) != n_source:
        _fail(path, f"map has {len(arr)} entries but {source_name} has {n_source} vertices "
                    "(a map A -> B needs one entry per vertex of A)")
    _check_range(path, arr, n_target, where)
    return arr


# ----------------------------------------------------------------------------- ground truth


def read_vertex_list(path, n_vertices: int | None = None) -> np.ndarray:
    """Read a ground-truth vertex list, returned 0-based. The base follows the extension:
    ``.vts`` is 1-based, ``.txt`` and ``.npy`` are 0-based.
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in GT_EXTENSIONS:
        _fail(path, f"unsupported ground-truth file type '{ext or '(none)'}' "
                    "(use .vts (1-based), .txt or .npy (0-based), or .baryc_gt)")
    one_based = ext == ".vts"
    arr, where = _read_column(path, "vertex indices", integer=True)
    if one_based:
        arr = arr - 1
    bad = (arr < 0) if n_vertices is None else ((arr < 0) | (arr >= n_vertices))
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        if one_based:
            rng = f"[1, {n_vertices}]" if n_vertices is not None else ">= 1"
            _fail(path, f"{where(k)}: index {arr[k] + 1} out of range (must be in {rng}; "
                        ".vts files are 1-based)")
        rng = f"[0, {n_vertices - 1}]" if n_vertices is not None else ">= 0"
        _fail(path, f"{where(k)}: index {arr[k]} out of range (must be in {rng}; "
                    ".txt/.npy ground truth is 0-based)")
    return arr


def read_baryc_gt(path, n_partial: int | None = None, n_faces_full: int | None = None):
    """Read a SHREC'16 ``.baryc_gt``: returns (face 0-based (n,), weights (n, 3))."""
    path = os.fspath(path)
    toks, lines = _rows(path, read_text(path), 4, "rows")
    arr = _to_float(path, toks, lines)

    def where(k):
        return f"line {lines[k]}"

    _check_finite(path, arr, where)
    face = _check_integral(path, arr[:, 0], where, what="face index") - 1
    if n_partial is not None and len(face) != n_partial:
        _fail(path, f"has {len(face)} rows but the partial shape has {n_partial} vertices "
                    "(one row per vertex is needed)")
    bad = (face < 0) | ((face >= n_faces_full) if n_faces_full is not None else False)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        rng = f"[1, {n_faces_full}]" if n_faces_full is not None else ">= 1"
        _fail(path, f"{where(k)}: face {face[k] + 1} out of range (must be in {rng}; faces are 1-based)")
    return face, arr[:, 1:4].copy()


def baryc_to_vertices(faces_full, face, weights) -> np.ndarray:
    """Vertex-level ground truth: the corner of each face with the largest weight."""
    faces_full = np.asarray(faces_full)
    return faces_full[face, np.argmax(weights, axis=1)].astype(np.int64)


# ----------------------------------------------------------------------------- per-vertex data


def read_scalars(path, n_vertices: int | None = None, of: str = "the mesh") -> np.ndarray:
    """One finite float per vertex (text, one per line, or .npy)."""
    arr, _ = _read_column(path, "values", integer=False)
    _check_length(os.fspath(path), arr, n_vertices, "scalar file", of)
    return arr


def read_labels(path, n_vertices: int | None = None, of: str = "the mesh") -> np.ndarray:
    """One integer label per vertex (text, one per line, or .npy)."""
    path = os.fspath(path)
    arr, _ = _read_column(path, "labels", integer=True)
    _check_length(path, arr, n_vertices, "label file", of)
    return arr


def read_pairs(path) -> list:
    """Pairs file: one ``nameA nameB`` per line (whitespace separated, ``#`` comments)."""
    path = os.fspath(path)
    toks, lines = _rows(path, read_text(path), 2, "pairs")
    out = []
    for (a, b), no in zip(toks, lines):
        if PAIR_SEPARATOR in a or PAIR_SEPARATOR in b or os.sep in a or os.sep in b:
            _fail(path, f"line {no}: a shape name may not contain '{PAIR_SEPARATOR}' or '{os.sep}'")
        out.append((a, b))
    return out
