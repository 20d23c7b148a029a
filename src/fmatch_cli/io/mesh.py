"""Reading, validating and repairing meshes: the `Mesh` value.

Everything downstream works on the cleaned mesh; `Mesh.kept` maps each cleaned
vertex to the user's original vertex index, and `Mesh.to_cleaned` maps each
original vertex to a cleaned one, so outputs always refer to the user's file.

The readers of OFF, OBJ, PLY (ascii/binary) and STL (ascii/binary) are our own: they
keep the file's vertex order, triangulate polygons as fans, and check every count
against the bytes actually present *before* allocating anything, so a header
announcing absurd counts, a truncated body or garbage gives a one-line
`InputError` naming the file. glTF/GLB, a scene format with buffers, accessors and
transforms, is read by trimesh (process=False keeps the buffer's vertex order);
docs/formats.md says why. `validate` is the single place where geometry is checked
and repaired.

Conventions (see the README's "Input meshes"):
- a file with vertices and no faces (OFF with 0 faces, OBJ without `f` lines,
  PLY without a face element) is a point cloud and uses the robust Laplacian;
- a file whose faces are all degenerate is an error (not a point cloud);
- STL stores each triangle's corners separately: identical corners are welded,
  vertices numbered in order of first appearance.
"""
from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError, reading
from .map_files import read_text

MESH_EXTENSIONS = (".off", ".obj", ".ply", ".stl", ".glb", ".gltf")
MAX_GLTF_BYTES = 2 << 30  # a glTF/GLB larger than this is refused before trimesh reads it

# Largest coordinate magnitude accepted (areas must not overflow float64).
MAX_COORD = 1e100


@dataclass
class Mesh:
    """A validated triangle mesh (or point cloud when ``faces`` is empty).

    vertices: (n, 3) float64, cleaned vertices.
    faces: (m, 3) int64 into ``vertices``; m == 0 for a point cloud.
    kept: (n,) int64, original index of each cleaned vertex.
    to_cleaned: (n_original,) int64, cleaned vertex standing for each original
        vertex (itself where kept, else the nearest kept vertex).
    open_surface: some edge has only one face (a boundary: a cut, a hole, a partial scan).
    longest_boundary: the length of the longest boundary loop over sqrt(the surface's area): 0
        for a closed surface, small for a scan's small holes, large for a cut (boundary_loops).
    """

    vertices: np.ndarray
    faces: np.ndarray
    kept: np.ndarray
    to_cleaned: np.ndarray
    path: str = ""
    warnings: list = field(default_factory=list)
    non_manifold: bool = False
    open_surface: bool = False
    n_components: int = 1
    longest_boundary: float = 0.0

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_original(self) -> int:
        return int(self.to_cleaned.shape[0])

    @property
    def is_point_cloud(self) -> bool:
        return self.faces.shape[0] == 0

    @property
    def needs_robust_laplacian(self) -> bool:
        return self.is_point_cloud or self.non_manifold


# ----------------------------------------------------------------------------- helpers


def _fail(path, msg):
    raise InputError(f"{path}: {msg}")


def _read_bytes(path) -> bytes:
    with reading(path, "mesh file"):
        with open(path, "rb") as fh:
            data = fh.read()
    if not data.strip():
        _fail(path, "file is empty")
    return data


def _read_text(path) -> str:
    return read_text(path, "mesh file", "not a text mesh file (binary data)", nonempty=True)


def _floats(path, tokens, what):
    """Parse a (rectangular) nested list / flat list of strings as float64."""
    try:
        return np.array(tokens, dtype=np.float64)
    except (ValueError, OverflowError, TypeError):
        _fail(path, f"non-numeric value in the {what}")


def _ints(path, tokens, what):
    try:
        return np.array(tokens, dtype=np.int64)
    except (ValueError, OverflowError, TypeError):
        _fail(path, f"non-integer or out-of-range value in the {what}")


def _count(path, token, what):
    try:
        n = int(token)
    except (ValueError, OverflowError, TypeError):
        _fail(path, f"bad {what} count '{str(token)[:20]}'")
    if n < 0:
        _fail(path, f"negative {what} count ({n})")
    return n


def fan_triangulate(counts, flat):
    """Triangles of polygons given by sizes `counts` and concatenated indices `flat`.

    Polygon (a, b, c, d, ...) gives (a, b, c), (a, c, d), ...; vectorised.
    """
    counts = np.asarray(counts, dtype=np.int64)
    flat = np.asarray(flat, dtype=np.int64)
    if len(counts) == 0:
        return np.zeros((0, 3), np.int64)
    if np.all(counts == 3):
        return flat.reshape(-1, 3)
    starts = np.cumsum(counts) - counts
    ntri = counts - 2
    poly = np.repeat(np.arange(len(counts)), ntri)
    j = np.arange(int(ntri.sum())) - np.repeat(np.cumsum(ntri) - ntri, ntri)
    s = starts[poly]
    return np.stack([flat[s], flat[s + j + 1], flat[s + j + 2]], axis=1)


# ----------------------------------------------------------------------------- OFF


def _content_lines(text):
    """Non-empty lines with '#' comments removed (CRLF and CR fine)."""
    out = []
    for ln in text.splitlines():
        if "#" in ln:
            ln = ln[: ln.index("#")]
        ln = ln.strip()
        if ln:
            out.append(ln)
    return out


def read_off(path):
    """Parse OFF (also COFF/NOFF/STOFF, CRLF, comments, counts on the header line).

    Returns (vertices (n, 3) float64, faces (m, 3) int64 after fan triangulation).
    """
    lines = _content_lines(_read_text(path))
    if not lines:
        _fail(path, "file has no content (only comments)")
    head = lines[0].split()
    tag = head[0]
    prefix = tag[:-3]
    if not tag.upper().endswith("OFF") or not set(prefix) <= set("STCN4n"):
        _fail(path, "not an OFF file (missing 'OFF' header)")
    if "4" in prefix or "n" in prefix:
        _fail(path, f"'{tag}' (4D / n-dimensional OFF) is not supported")
    rest = head[1:]
    pos = 1
    if rest and rest[0].upper() == "BINARY":
        _fail(path, "binary OFF is not supported (convert it to ASCII OFF, PLY or OBJ)")
    if not rest:
        if len(lines) < 2:
            _fail(path, "truncated OFF file (no counts line)")
        rest = lines[1].split()
        pos = 2
    if len(rest) < 2:
        _fail(path, "bad OFF counts line (need 'vertices faces [edges]')")
    nv = _count(path, rest[0], "vertex")
    nf = _count(path, rest[1], "face")
    body = len(lines) - pos
    if nv + nf != body:
        what = "truncated OFF file" if nv + nf > body else "OFF body longer than its header says"
        _fail(path, f"{what}: header announces {nv} vertices and {nf} faces "
                    f"but the body has {body} lines")
    vrows = [ln.split() for ln in lines[pos:pos + nv]]
    if any(len(r) < 3 for r in vrows):
        _fail(path, "a vertex line has fewer than 3 coordinates")
    verts = _floats(path, [r[:3] for r in vrows], "vertex coordinates").reshape(-1, 3)
    frows = [ln.split() for ln in lines[pos + nv:pos + nv + nf]]
    if all(len(r) == 4 and r[0] == "3" for r in frows):  # all plain triangles: one conversion
        return verts, _ints(path, [r[1:] for r in frows], "face indices").reshape(-1, 3)
    counts, flat = [], []
    for tok, ln in zip(frows, lines[pos + nv:pos + nv + nf]):
        cnt = _ints(path, tok[:1], "face lines")[0]
        if cnt < 3 or len(tok) < cnt + 1:
            _fail(path, f"bad face line '{ln[:40]}' (needs a count >= 3 and that many indices)")
        counts.append(cnt)
        flat.extend(tok[1:1 + cnt])
    faces = fan_triangulate(counts, _ints(path, flat, "face indices"))
    return verts, faces


# ----------------------------------------------------------------------------- OBJ


def read_obj(path):
    """Parse the `v` and `f` lines of an OBJ (v/vt/vn tokens, negative indices)."""
    vrows, counts, flat, base = [], [], [], []
    for ln in _read_text(path).splitlines():
        if "#" in ln:
            ln = ln[: ln.index("#")]
        tok = ln.split()
        if not tok:
            continue
        key = tok[0]
        if key == "v":
            if len(tok) < 4:
                _fail(path, "a 'v' line has fewer than 3 coordinates")
            vrows.append(tok[1:4])
        elif key == "f":
            idx = tok[1:]
            if len(idx) < 3:
                _fail(path, "a face has fewer than 3 vertices")
            if "/" in ln:
                idx = [t.partition("/")[0] for t in idx]
            counts.append(len(idx))
            flat.extend(idx)
            base.append(len(vrows))
    if not vrows:
        _fail(path, "no vertices ('v' lines) in OBJ file")
    verts = _floats(path, vrows, "vertex coordinates").reshape(-1, 3)
    if not counts:
        return verts, np.zeros((0, 3), np.int64)
    idx = _ints(path, flat, "face indices")
    if np.any(idx == 0):
        _fail(path, "face index 0 (OBJ indices start at 1)")
    nbase = np.repeat(np.asarray(base, np.int64), counts)
    idx = np.where(idx > 0, idx - 1, nbase + idx)  # negative = relative to the vertices so far
    return verts, fan_triangulate(counts, idx)


# ----------------------------------------------------------------------------- PLY

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _ply_header(path, data):
    if not data.startswith(b"ply"):
        _fail(path, "not a PLY file (missing 'ply' header)")
    end = data.find(b"end_header")
    if end < 0:
        _fail(path, "truncated PLY header (no 'end_header')")
    nl = data.find(b"\n", end)
    body_start = len(data) if nl < 0 else nl + 1
    header = data[:end].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements = []  # [name, count, [(kind, name, type, count_type)]]
    for ln in header[1:]:
        tok = ln.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            if len(tok) < 2 or tok[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                _fail(path, f"unknown PLY format '{' '.join(tok[1:])[:40]}'")
            fmt = tok[1]
        elif tok[0] == "element":
            if len(tok) != 3:
                _fail(path, f"bad PLY header line '{ln[:40]}'")
            elements.append([tok[1], _count(path, tok[2], f"PLY '{tok[1][:20]}'"), []])
        elif tok[0] == "property":
            if not elements:
                _fail(path, "PLY property before any element")
            if len(tok) == 5 and tok[1] == "list":
                if tok[2] not in _PLY_TYPES or tok[3] not in _PLY_TYPES:
                    _fail(path, f"unknown PLY type in '{ln[:40]}'")
                if _PLY_TYPES[tok[2]][0] == "f":
                    _fail(path, f"PLY list count type must be an integer in '{ln[:40]}'")
                elements[-1][2].append(("list", tok[4], _PLY_TYPES[tok[3]], _PLY_TYPES[tok[2]]))
            elif len(tok) == 3 and tok[1] in _PLY_TYPES:
                elements[-1][2].append(("scalar", tok[2], _PLY_TYPES[tok[1]], None))
            else:
                _fail(path, f"bad PLY property line '{ln[:40]}'")
        else:
            _fail(path, f"bad PLY header line '{ln[:40]}'")
    if fmt is None:
        _fail(path, "PLY header has no 'format' line")
    return fmt, elements, body_start


def _ply_ascii(path, body, elements):
    """{element: {property: (values, list_counts or None)}} from an ascii body."""
    tokens = body.decode("ascii", errors="replace").split()
    pos, out = 0, {}
    for name, count, props in elements:
        if count and not props:
            _fail(path, f"PLY element '{name[:20]}' has no properties")
        if count * len(props) > len(tokens) - pos:
            _fail(path, f"truncated PLY file: header announces {count} '{name[:20]}' rows "
                        f"but the body has only {len(tokens) - pos} values left")
        cols, pos = _ply_ascii_uniform(tokens, pos, count, props)
        if cols is None:  # lists of varying length: walk the rows
            vals = {p[1]: [] for p in props}
            cnts = {p[1]: [] for p in props}
            for _ in range(count):
                for kind, pname, _t, _c in props:
                    if pos >= len(tokens):
                        _fail(path, f"truncated PLY file in element '{name[:20]}'")
                    if kind == "scalar":
                        vals[pname].append(tokens[pos])
                        pos += 1
                    else:
                        c = _count(path, tokens[pos], "PLY list")
                        if pos + 1 + c > len(tokens):
                            _fail(path, f"truncated PLY file in element '{name[:20]}'")
                        cnts[pname].append(c)
                        vals[pname].extend(tokens[pos + 1:pos + 1 + c])
                        pos += 1 + c
            cols = {p[1]: (vals[p[1]], np.asarray(cnts[p[1]], np.int64) if p[0] == "list" else None)
                    for p in props}
        out[name] = cols
    if pos != len(tokens):
        _fail(path, f"PLY body longer than its header says ({len(tokens) - pos} extra values)")
    return out


def _ply_ascii_uniform(tokens, pos, count, props):
    """The common case, every list as long as in the first row: (columns, new pos),
    or (None, pos) where that does not hold."""
    lens, p = [], pos
    for kind, *_ in props:
        if count == 0:
            break
        if p >= len(tokens):
            return None, pos
        if kind == "scalar":
            p += 1
        else:
            try:
                c = int(tokens[p])
            except (ValueError, OverflowError):
                return None, pos
            if c < 0:
                return None, pos
            lens.append(c)
            p += 1 + c
    width = p - pos
    if count * width > len(tokens) - pos:
        return None, pos
    block = tokens[pos:pos + count * width]
    cols, col, li = {}, 0, 0
    for kind, pname, _t, _c in props:
        if kind == "scalar":
            cols[pname] = (block[col::width] if count else [], None)
            col += 1
        else:
            c = lens[li] if count else 0
            li += 1
            if count and len(set(block[col::width])) != 1:
                return None, pos
            vals = [t for row in zip(*[block[col + 1 + i::width] for i in range(c)]) for t in row]
            cols[pname] = (vals, np.full(count, c, np.int64))
            col += 1 + c
    return cols, pos + count * width


def _ply_binary(path, body, elements, fmt):
    """{element: {property: (values, list_counts or None)}} from a binary body."""
    end = "<" if fmt == "binary_little_endian" else ">"
    pos, out = 0, {}
    n = len(body)
    for name, count, props in elements:
        if count and not props:
            _fail(path, f"PLY element '{name[:20]}' has no properties")
        min_row = sum(np.dtype(p[2] if p[0] == "scalar" else p[3]).itemsize for p in props)
        if count * min_row > n - pos:
            _fail(path, f"truncated PLY file: header announces {count} '{name[:20]}' rows "
                        f"({count * min_row} bytes at least) but only {n - pos} bytes follow")
        if count == 0:
            out[name] = {p[1]: (np.zeros(0), np.zeros(0, np.int64) if p[0] == "list" else None)
                         for p in props}
            continue
        # fixed layout from the first row's list lengths, verified on every row
        fields, p, lens = [], pos, []
        for i, (kind, pname, t, ct) in enumerate(props):
            if kind == "scalar":
                fields.append((f"p{i}", end + t))
                p += np.dtype(t).itemsize
            else:
                csz = np.dtype(ct).itemsize
                if p + csz > n:
                    _fail(path, f"truncated PLY file in element '{name[:20]}'")
                c = max(int(np.frombuffer(body, end + ct, 1, p)[0]), 0)
                lens.append(c)
                fields.append((f"c{i}", end + ct))
                fields.append((f"p{i}", end + t, (c,)))
                p += csz + c * np.dtype(t).itemsize
        dt = np.dtype(fields)
        if count * dt.itemsize <= n - pos:
            arr = np.frombuffer(body, dt, count, pos)
            li = iter(lens)
            if all(np.all(arr[f"c{i}"] == next(li)) for i, pr in enumerate(props) if pr[0] == "list"):
                cols = {}
                for i, (kind, pname, _t, _c) in enumerate(props):
                    v = arr[f"p{i}"]
                    cols[pname] = (v.reshape(-1), arr[f"c{i}"].astype(np.int64)) if kind == "list" \
                        else (v, None)
                out[name] = cols
                pos += count * dt.itemsize
                continue
        # lists of varying length: walk the rows (bounded: each needs >= min_row bytes)
        vals = {p_[1]: [] for p_ in props}
        cnts = {p_[1]: [] for p_ in props}
        for _ in range(count):
            for kind, pname, t, ct in props:
                if kind == "scalar":
                    sz = np.dtype(t).itemsize
                    if pos + sz > n:
                        _fail(path, f"truncated PLY file in element '{name[:20]}'")
                    vals[pname].append(np.frombuffer(body, end + t, 1, pos)[0])
                    pos += sz
                else:
                    csz, isz = np.dtype(ct).itemsize, np.dtype(t).itemsize
                    if pos + csz > n:
                        _fail(path, f"truncated PLY file in element '{name[:20]}'")
                    c = int(np.frombuffer(body, end + ct, 1, pos)[0])
                    if c < 0 or pos + csz + c * isz > n:
                        _fail(path, f"truncated PLY file in element '{name[:20]}'")
                    vals[pname].append(np.frombuffer(body, end + t, c, pos + csz))
                    cnts[pname].append(c)
                    pos += csz + c * isz
        out[name] = {p_[1]: ((np.concatenate(vals[p_[1]]) if vals[p_[1]] else np.zeros(0)),
                             np.asarray(cnts[p_[1]], np.int64)) if p_[0] == "list"
                     else (np.asarray(vals[p_[1]]), None) for p_ in props}
    if body[pos:].strip(b" \t\r\n\x00"):
        _fail(path, f"PLY body longer than its header says ({n - pos} extra bytes)")
    return out


def read_ply(path):
    """Parse PLY (ascii, binary little/big endian); vertex x, y, z and face vertex_indices."""
    data = _read_bytes(path)
    fmt, elements, body_start = _ply_header(path, data)
    body = data[body_start:]
    parsed = (_ply_ascii(path, body, elements) if fmt == "ascii"
              else _ply_binary(path, body, elements, fmt))
    byname = {e[0]: e for e in elements}
    if "vertex" not in byname:
        _fail(path, "PLY file has no 'vertex' element")
    vcols = parsed["vertex"]
    for c in "xyz":
        if c not in vcols or vcols[c][1] is not None:
            _fail(path, f"PLY vertex element has no scalar '{c}' property")
    nv = byname["vertex"][1]
    verts = np.stack([_floats(path, vcols[c][0], "vertex coordinates") for c in "xyz"], axis=1) \
        if nv else np.zeros((0, 3))
    faces = np.zeros((0, 3), np.int64)
    if "face" in byname and byname["face"][1] > 0:
        fcols = parsed["face"]
        lp = [k for k in ("vertex_indices", "vertex_index") if k in fcols and fcols[k][1] is not None]
        if not lp:
            _fail(path, "PLY face element has no 'vertex_indices' list")
        flat, counts = fcols[lp[0]]
        if isinstance(flat, np.ndarray):
            if flat.dtype.kind == "f":
                if not np.all(np.isfinite(flat)) or np.any(flat != np.round(flat)):
                    _fail(path, "non-integer value in the face indices")
                if flat.size and np.abs(flat).max() > 2 ** 62:
                    _fail(path, "face index out of range")
            flat = flat.astype(np.int64)
        else:
            flat = _ints(path, flat, "face indices")
        if np.any(counts < 3):
            _fail(path, "a PLY face has fewer than 3 vertices")
        faces = fan_triangulate(counts, flat)
    return verts, faces


# ----------------------------------------------------------------------------- STL


def read_stl(path):
    """Parse STL (binary or ascii); corners welded in order of first appearance."""
    data = _read_bytes(path)
    if len(data) >= 84:
        n = struct.unpack_from("<I", data, 80)[0]
        if len(data) == 84 + 50 * n:
            rec = np.frombuffer(data, np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]), n, 84)
            corners = rec["v"].reshape(-1, 3).astype(np.float64)
            return _weld(path, corners)
    head = data.lstrip()[:5].lower()
    if head != b"solid" or b"\x00" in data:
        n = struct.unpack_from("<I", data, 80)[0] if len(data) >= 84 else 0
        _fail(path, f"not a valid STL file (binary STL announcing {n} triangles needs "
                    f"{84 + 50 * n} bytes, file has {len(data)})")
    tok = data.decode("ascii", errors="replace").lower().split()
    nfacet = tok.count("facet")
    nend = tok.count("endfacet")
    vals = []
    i = 0
    while True:
        try:
            i = tok.index("vertex", i)
        except ValueError:
            break
        vals.append(tok[i + 1:i + 4])
        if len(vals[-1]) < 3:
            _fail(path, "truncated STL file (a vertex has fewer than 3 coordinates)")
        i += 4
    if not vals:
        _fail(path, "STL file has no triangles")
    if len(vals) % 3 or nfacet != nend or 3 * nfacet != len(vals):
        _fail(path, f"truncated or malformed ASCII STL ({nfacet} facets, {nend} closed, "
                    f"{len(vals)} vertices)")
    return _weld(path, _floats(path, vals, "vertex coordinates").reshape(-1, 3))


def _weld(path, corners):
    if len(corners) == 0:
        _fail(path, "STL file has no triangles")
    if not np.all(np.isfinite(corners)):
        _fail(path, "STL file has NaN or infinite coordinates")
    corners = corners + 0.0  # -0.0 -> 0.0
    _, first, inv = np.unique(corners, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return corners[first[order]], rank[inv.reshape(-1)].reshape(-1, 3)


# ----------------------------------------------------------------------------- glTF / GLB


def read_gltf(path):
    """glTF 2.0 (.gltf with its buffers, or binary .glb) through trimesh, process=False: the
    vertices in buffer order, primitive after primitive, with the scene's transforms applied;
    a scene without triangles is an error. Every failure is one InputError line."""
    import logging

    import trimesh

    with reading(path, "mesh file"):
        size = os.path.getsize(path)
        with open(path, "rb"):
            pass
    if size == 0:
        _fail(path, "file is empty")
    if size > MAX_GLTF_BYTES:
        _fail(path, f"glTF file of {size} bytes is larger than the {MAX_GLTF_BYTES} accepted")
    log = logging.getLogger("trimesh")
    was, log.disabled = log.disabled, True  # its log lines would be more than the one error line
    try:
        loaded = trimesh.load(path, process=False, force="mesh")
        verts = np.asarray(loaded.vertices, dtype=np.float64)
        faces = np.asarray(loaded.faces, dtype=np.int64)
    except Exception as exc:  # trimesh raises many kinds; all mean an unreadable file
        msg = (str(exc).splitlines() or [type(exc).__name__])[0][:120]
        _fail(path, f"cannot read glTF ({msg})")
    finally:
        log.disabled = was
    if len(verts) == 0:
        _fail(path, "glTF file has no mesh (no vertices)")
    return verts, faces.reshape(-1, 3)


# ----------------------------------------------------------------------------- validation


def triangle_arrays(verts, faces, needs: str):
    """(verts (n, 3) float64, faces (m, 3) int64) of array-likes; InputError(needs) where there
    are no faces (a point cloud)."""
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0:
        raise InputError(needs)
    return verts, faces


def face_areas(v, f) -> np.ndarray:
    """(m,) area of each triangle of vertices v (n, 3) and faces f (m, 3)."""
    v, f = np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)


def unique_edges(faces, n):
    """Undirected edges (E, 2) (i < j) and how many faces use each (E,)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e.sort(axis=1)
    key = e[:, 0] * np.int64(n) + e[:, 1]
    uk, counts = np.unique(key, return_counts=True)
    return np.stack([uk // n, uk % n], axis=1), counts


def components(n, edges):
    """(count, labels (n,)) of the connected pieces of the graph with undirected edges (E, 2).

    Labels are numbered by each piece's lowest vertex, as scipy's connected_components
    numbers them. Plain numpy (min-label hooking and pointer jumping, O(E) a round, a few
    rounds), so that reading a mesh does not import scipy.
    """
    labels = np.arange(n)
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    while len(edges):
        lu, lv = labels[edges[:, 0]], labels[edges[:, 1]]
        differ = lu != lv
        if not differ.any():
            break
        lu, lv = lu[differ], lv[differ]
        low = np.minimum(lu, lv)
        np.minimum.at(labels, lu, low)  # hook each root onto the lowest root it touches
        np.minimum.at(labels, lv, low)
        while True:  # every vertex points at its root again
            nxt = labels[labels]
            if np.array_equal(nxt, labels):
                break
            labels = nxt
        edges = edges[differ]
    roots, labels = np.unique(labels, return_inverse=True)
    return len(roots), labels.reshape(-1)


def boundary_loops(verts, edges, counts) -> np.ndarray:
    """(loops,) the lengths of the boundary's connected pieces (its loops): the edges (E, 2) used
    by one face (counts == 1) of unique_edges, joined where they share a vertex."""
    b = edges[counts == 1]
    if not len(b):
        return np.zeros(0)
    length = np.linalg.norm(verts[b[:, 0]] - verts[b[:, 1]], axis=1)
    _, labels = components(len(verts), b)
    return np.bincount(labels[b[:, 0]], weights=length)[np.unique(labels[b[:, 0]])]


def validate(path, verts, faces, min_vertices: int = 3) -> Mesh:
    """Check and repair raw arrays; raise InputError with a one-line message."""
    warnings = []
    verts = np.asarray(verts, dtype=np.float64)
    if verts.ndim != 2 or verts.shape[1] != 3:
        _fail(path, "vertices must be an (n, 3) array")
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n0 = verts.shape[0]
    if n0 == 0:
        _fail(path, "mesh has no vertices")
    finite = np.isfinite(verts).all(axis=1)
    if not finite.all():
        bad = int(np.count_nonzero(~finite))
        _fail(path, f"{bad} vertices have NaN or infinite coordinates (first: vertex {int(np.argmin(finite))})")
    if np.abs(verts).max() > MAX_COORD:
        _fail(path, f"vertex coordinates too large (|x| > {MAX_COORD:g})")
    if len(faces):
        if faces.min() < 0:
            _fail(path, f"negative face index {int(faces.min())} (indices must be in [0, {n0 - 1}])")
        if faces.max() >= n0:
            _fail(path, f"face index {int(faces.max())} out of range (the mesh has {n0} vertices, "
                        f"indices must be in [0, {n0 - 1}])")
        repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
        areas = face_areas(verts, faces)
        scale = max(float(np.ptp(verts, axis=0).max()), 1e-300)
        zero = areas <= 1e-14 * scale * scale
        degenerate = repeated | zero
        if degenerate.all():
            _fail(path, f"all {len(faces)} faces are degenerate (zero area)")
        if degenerate.any():
            warnings.append(f"removed {int(degenerate.sum())} degenerate (zero-area) faces")
            faces = faces[~degenerate]
        sf = np.sort(faces, axis=1)
        key = (sf[:, 0] * np.int64(n0) + sf[:, 1]) * np.int64(n0) + sf[:, 2] if n0 < 2 ** 21 else None
        if key is not None:
            _, first = np.unique(key, return_index=True)
        else:
            _, first = np.unique(sf, axis=0, return_index=True)
        if len(first) < len(faces):
            warnings.append(f"removed {len(faces) - len(first)} duplicate faces")
            faces = faces[np.sort(first)]
    point_cloud = len(faces) == 0
    if point_cloud:
        # exact duplicate points break the point-cloud Laplacian: merge them
        _, first, inv = np.unique(verts + 0.0, axis=0, return_index=True, return_inverse=True)
        kept = np.sort(first)
        if len(kept) < n0:
            warnings.append(f"merged {n0 - len(kept)} duplicate points "
                            "(outputs still index the original points)")
        remap = np.full(n0, -1, np.int64)
        remap[kept] = np.arange(len(kept))
        to_cleaned = remap[first[inv.reshape(-1)]]
        v, f = verts[kept], faces
    else:
        used = np.zeros(n0, bool)
        used[faces.ravel()] = True
        kept = np.flatnonzero(used)
        if len(kept) < n0:
            warnings.append(f"removed {n0 - len(kept)} unreferenced vertices "
                            "(outputs still index the original vertices)")
        remap = np.full(n0, -1, np.int64)
        remap[kept] = np.arange(len(kept))
        v = verts[kept]
        f = remap[faces]
        to_cleaned = remap.copy()
        if len(kept) < n0:
            from scipy.spatial import cKDTree

            lost = np.flatnonzero(remap < 0)
            to_cleaned[lost] = cKDTree(v).query(verts[lost])[1]
    if len(v) < min_vertices:
        merged = f" after merging {n0 - len(v)} duplicate points" if point_cloud and len(v) < n0 else ""
        _fail(path, f"mesh has {len(v)} usable vertices{merged}; at least {min_vertices} are needed"
                    + (f" for k={min_vertices - 1} eigenfunctions (use a smaller --k)" if min_vertices > 3 else ""))
    if np.ptp(v, axis=0).max() <= 0:
        _fail(path, "all vertices coincide")
    if point_cloud:
        c = v - v.mean(0)
        sv = np.linalg.svd(c[:: max(1, len(c) // 20000)], compute_uv=False)
        if sv[1] <= 1e-9 * sv[0]:
            _fail(path, "point cloud is degenerate (all points on a line)")
    non_manifold = open_surface = False
    ncomp, longest = 1, 0.0
    if not point_cloud:
        edges, counts = unique_edges(f, len(v))
        open_surface = bool((counts == 1).any())
        if open_surface:
            longest = float(boundary_loops(v, edges, counts).max() / np.sqrt(max(face_areas(v, f).sum(), 1e-300)))
        if (counts > 2).any():
            non_manifold = True
            warnings.append(f"{int((counts > 2).sum())} non-manifold edges: using the robust Laplacian")
        ncomp, labels = components(len(v), edges)
        if ncomp > 1:
            sizes = np.sort(np.bincount(labels))[::-1]
            warnings.append(f"mesh has {ncomp} disconnected pieces (vertices: "
                            f"{', '.join(map(str, sizes[:5]))}{', ...' if ncomp > 5 else ''}); "
                            "each piece is matched through the shared spectrum")
    return Mesh(vertices=v, faces=f, kept=kept, to_cleaned=to_cleaned, path=str(path),
                warnings=warnings, non_manifold=non_manifold, open_surface=open_surface, n_components=int(ncomp),
                longest_boundary=longest)


_READERS = {".off": read_off, ".obj": read_obj, ".ply": read_ply, ".stl": read_stl, ".glb": read_gltf,
            ".gltf": read_gltf}


def load_mesh(path, min_vertices: int = 3) -> Mesh:
    """Read and validate a mesh file (.off, .obj, .ply, .stl, .glb, .gltf); InputError on bad input."""
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in MESH_EXTENSIONS:
        if os.path.isdir(path):
            _fail(path, "is a directory, not a mesh file")
        _fail(path, f"unsupported file type '{ext}' (use {', '.join(MESH_EXTENSIONS)})")
    verts, faces = _READERS[ext](path)
    return validate(path, verts, faces, min_vertices=min_vertices)


def find_meshes(paths) -> list:
    """Expand files and folders into a list of mesh files (a folder's entries with a mesh
    extension, sorted by name; anything named explicitly is kept as given, so a missing
    file, or a folder inside a folder that is named like a mesh, is reported by
    `load_mesh`)."""
    out = []
    for p in paths:
        p = os.fspath(p)
        if os.path.isdir(p):
            for name in sorted(os.listdir(p)):
                if name.lower().endswith(MESH_EXTENSIONS):
                    out.append(os.path.join(p, name))
        else:
            out.append(p)
    return out
