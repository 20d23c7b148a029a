"""Reading, validating and repairing meshes: the `Mesh` value.

Everything downstream works on the cleaned mesh; `Mesh.kept` maps each cleaned
vertex to the user's original vertex index, and `Mesh.to_cleaned` maps each
original vertex to a cleaned one, so outputs always refer to the user's file.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError

MESH_EXTENSIONS = (".off", ".obj", ".ply", ".stl")


@dataclass
class Mesh:
    """A validated triangle mesh (or point cloud when ``faces`` is empty).

    vertices: (n, 3) float64, cleaned vertices.
    faces: (m, 3) int64 into ``vertices``; m == 0 for a point cloud.
    kept: (n,) int64, original index of each cleaned vertex.
    to_cleaned: (n_original,) int64, cleaned vertex standing for each original
        vertex (itself where kept, else the nearest kept vertex).
    """

    vertices: np.ndarray
    faces: np.ndarray
    kept: np.ndarray
    to_cleaned: np.ndarray
    path: str = ""
    warnings: list = field(default_factory=list)
    non_manifold: bool = False
    n_components: int = 1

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


# ----------------------------------------------------------------------------- readers


def _fail(path, msg):
    raise InputError(f"{path}: {msg}")


def _strip_comment(line: str) -> str:
    i = line.find("#")
    return (line if i < 0 else line[:i]).strip()


def _read_text(path) -> str:
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except FileNotFoundError:
        _fail(path, "no such file")
    except IsADirectoryError:
        _fail(path, "is a directory, not a mesh file")
    except OSError as exc:
        _fail(path, f"cannot read file ({exc.strerror})")
    if not data.strip():
        _fail(path, "file is empty")
    if b"\x00" in data[:4096]:
        _fail(path, "not a text mesh file (binary data)")
    return data.decode("utf-8", errors="replace")


def _parse_floats(path, rows, what):
    try:
        arr = np.array([r[:3] for r in rows], dtype=np.float64)
    except ValueError:
        _fail(path, f"{what}: non-numeric coordinate")
    if arr.ndim != 2 or arr.shape[1] != 3:
        _fail(path, f"{what}: every vertex needs 3 coordinates")
    return arr


def read_off(path):
    """Parse OFF (also COFF/NOFF, CRLF, comments, counts on the header line)."""
    lines = [s for s in (_strip_comment(ln) for ln in _read_text(path).splitlines()) if s]
    head = lines[0].split()
    if not head[0].upper().endswith("OFF"):
        _fail(path, "not an OFF file (missing 'OFF' header)")
    rest = head[1:]
    pos = 1
    if not rest:
        if len(lines) < 2:
            _fail(path, "truncated OFF file (no counts line)")
        rest = lines[1].split()
        pos = 2
    try:
        nv, nf = int(rest[0]), int(rest[1])
    except (ValueError, IndexError):
        _fail(path, "bad OFF counts line")
    if nv < 0 or nf < 0:
        _fail(path, f"negative counts in OFF header ({nv} vertices, {nf} faces)")
    body = len(lines) - pos
    if nv + nf > body:
        _fail(path, f"truncated OFF file: header announces {nv} vertices and {nf} faces "
                    f"but the body has {body} lines")
    vrows = [ln.split() for ln in lines[pos:pos + nv]]
    if any(len(r) < 3 for r in vrows):
        _fail(path, "a vertex line has fewer than 3 coordinates")
    verts = _parse_floats(path, vrows, "vertices")
    polys = []
    for ln in lines[pos + nv:pos + nv + nf]:
        tok = ln.split()
        try:
            cnt = int(tok[0])
            idx = [int(t) for t in tok[1:1 + cnt]]
        except ValueError:
            _fail(path, "non-integer face index")
        if cnt < 3 or len(idx) != cnt:
            _fail(path, f"bad face line '{ln[:40]}'")
        polys.append(idx)
    return verts, polys


def read_obj(path):
    """Parse the `v` and `f` lines of an OBJ (v/vt/vn tokens, negative indices)."""
    vrows, polys = [], []
    for ln in _read_text(path).splitlines():
        ln = _strip_comment(ln)
        if ln.startswith("v "):
            vrows.append(ln.split()[1:])
        elif ln.startswith("f "):
            try:
                idx = [int(t.split("/")[0]) for t in ln.split()[1:]]
            except ValueError:
                _fail(path, f"bad face line '{ln[:40]}'")
            nv = len(vrows)
            polys.append([i - 1 if i > 0 else nv + i for i in idx])
    if not vrows:
        _fail(path, "no vertices in OBJ file")
    if any(len(r) < 3 for r in vrows):
        _fail(path, "a vertex line has fewer than 3 coordinates")
    for p in polys:
        if len(p) < 3:
            _fail(path, "a face has fewer than 3 vertices")
    return _parse_floats(path, vrows, "vertices"), polys


def read_with_trimesh(path):
    """PLY and STL through trimesh with process=False (vertex order kept)."""
    import trimesh

    if not os.path.isfile(path):
        _fail(path, "no such file" if not os.path.exists(path) else "not a regular file")
    if os.path.getsize(path) == 0:
        _fail(path, "file is empty")
    try:
        obj = trimesh.load(path, process=False)
    except Exception as exc:  # trimesh raises many types on garbage
        _fail(path, f"cannot parse file ({type(exc).__name__}: {str(exc)[:80]})")
    if isinstance(obj, trimesh.Scene):
        geoms = list(obj.geometry.values())
        if len(geoms) != 1:
            _fail(path, f"file holds {len(geoms)} geometries; fmatch needs exactly one")
        obj = geoms[0]
    verts = np.asarray(getattr(obj, "vertices", np.zeros((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(obj, "faces", np.zeros((0, 3))), dtype=np.int64)
    if path.lower().endswith(".stl") and len(faces):
        # STL stores every triangle's corners separately: weld them.
        verts, inv = np.unique(verts, axis=0, return_inverse=True)
        faces = inv.reshape(-1)[faces]
    return verts, faces


def _triangulate(path, polys, nv):
    if not polys:
        return np.zeros((0, 3), np.int64)
    if all(len(p) == 3 for p in polys):
        faces = np.asarray(polys, dtype=np.int64)
    else:
        tris = [(p[0], p[i], p[i + 1]) for p in polys for i in range(1, len(p) - 1)]
        faces = np.asarray(tris, dtype=np.int64)
    return faces


# ----------------------------------------------------------------------------- validation


def _face_areas(v, f):
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)


def _components(n, f):
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    if len(f) == 0:
        return 1, np.zeros(n, int)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    return connected_components(g, directed=False)


def validate(path, verts, faces, min_vertices: int = 3) -> Mesh:
    """Check and repair raw arrays; raise InputError with a one-line message."""
    warnings = []
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n0 = verts.shape[0]
    if n0 == 0:
        _fail(path, "mesh has no vertices")
    if not np.all(np.isfinite(verts)):
        bad = int(np.count_nonzero(~np.isfinite(verts).all(axis=1)))
        _fail(path, f"{bad} vertices have NaN or infinite coordinates")
    if len(faces):
        if faces.min() < 0 or faces.max() >= n0:
            _fail(path, f"face index out of range (indices must be in [0, {n0 - 1}])")
        repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
        areas = _face_areas(verts, faces)
        scale = max(np.ptp(verts, axis=0).max(), 1e-300)
        zero = areas <= 1e-14 * scale * scale
        degenerate = repeated | zero
        if degenerate.all():
            _fail(path, "all faces are degenerate (zero area)")
        if degenerate.any():
            warnings.append(f"removed {int(degenerate.sum())} degenerate (zero-area) faces")
            faces = faces[~degenerate]
        _, first = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
        if len(first) < len(faces):
            warnings.append(f"removed {len(faces) - len(first)} duplicate faces")
            faces = faces[np.sort(first)]
    point_cloud = len(faces) == 0
    if point_cloud:
        kept = np.arange(n0)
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
    f = remap[faces] if len(faces) else faces
    if len(kept) < n0:
        from scipy.spatial import cKDTree

        to_cleaned = remap.copy()
        lost = np.flatnonzero(remap < 0)
        to_cleaned[lost] = cKDTree(v).query(verts[lost])[1]
    else:
        to_cleaned = remap
    if len(v) < min_vertices:
        _fail(path, f"mesh has {len(v)} usable vertices; at least {min_vertices} are needed")
    if np.ptp(v, axis=0).max() <= 0:
        _fail(path, "all vertices coincide")
    non_manifold = False
    ncomp = 1
    if not point_cloud:
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        _, counts = np.unique(e, axis=0, return_counts=True)
        if (counts > 2).any():
            non_manifold = True
            warnings.append(f"{int((counts > 2).sum())} non-manifold edges: using the robust Laplacian")
        ncomp, labels = _components(len(v), f)
        if ncomp > 1:
            sizes = np.sort(np.bincount(labels))[::-1]
            warnings.append(f"mesh has {ncomp} disconnected pieces (vertices: "
                            f"{', '.join(map(str, sizes[:5]))}{', ...' if ncomp > 5 else ''}); "
                            "each piece is matched through the shared spectrum")
    return Mesh(vertices=v, faces=f, kept=kept, to_cleaned=to_cleaned, path=str(path),
                warnings=warnings, non_manifold=non_manifold, n_components=int(ncomp))


def load_mesh(path, min_vertices: int = 3) -> Mesh:
    """Read and validate a mesh file (.off, .obj, .ply, .stl)."""
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in MESH_EXTENSIONS:
        _fail(path, f"unsupported file type '{ext}' (use {', '.join(MESH_EXTENSIONS)})")
    if ext == ".off":
        verts, polys = read_off(path)
        faces = _triangulate(path, polys, len(verts))
    elif ext == ".obj":
        verts, polys = read_obj(path)
        faces = _triangulate(path, polys, len(verts))
    else:
        verts, faces = read_with_trimesh(path)
    return validate(path, verts, faces, min_vertices=min_vertices)


def find_meshes(paths) -> list:
    """Expand files and folders into a sorted list of mesh files."""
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
