"""Visualising a map: colour B, pull the colours back to A through the map, write PLYs.

Vertex i of A takes the colour of vertex ``p2p_ab[i]`` of B. B's colour is a
smooth reference colouring (RGB from its coordinates in its principal frame), a
user scalar (through a colormap) or integer labels (a categorical palette).
Outputs are binary little-endian PLYs with ``uchar red green blue`` vertex
colours (MeshLab, Blender), written atomically, plus an optional side-by-side PNG
(matplotlib, Agg, painter's algorithm).
"""
from __future__ import annotations

import io
import os

import numpy as np

MAX_RENDER_FACES = 150_000


# ----------------------------------------------------------------------------- geometry


def original_arrays(mesh):
    """Vertices and faces in the user's file numbering (dropped vertices sit on their stand-in)."""
    verts = mesh.vertices[mesh.to_cleaned]
    faces = mesh.kept[mesh.faces] if len(mesh.faces) else np.zeros((0, 3), np.int64)
    return verts, faces


def principal_frame(verts) -> tuple:
    """(centre, R) with R's columns the principal axes (largest variance first), right-handed.

    Each axis is signed to agree with the world axis it is closest to, so upright
    shapes stay upright.
    """
    v = np.asarray(verts, dtype=np.float64)
    c = v.mean(axis=0)
    _, vec = np.linalg.eigh(np.cov((v - c).T) + 1e-18 * np.eye(3))
    R = vec[:, ::-1].copy()
    for j in range(2):
        k = int(np.argmax(np.abs(R[:, j])))
        if R[k, j] < 0:
            R[:, j] *= -1
    R[:, 2] = np.cross(R[:, 0], R[:, 1])
    return c, R


# ----------------------------------------------------------------------------- colours


def reference_colors(verts) -> np.ndarray:
    """Smooth RGB (uint8 (n, 3)): the coordinates in the principal frame, scaled to [0.08, 0.92]."""
    c, R = principal_frame(verts)
    p = (np.asarray(verts, dtype=np.float64) - c) @ R
    lo, hi = p.min(axis=0), p.max(axis=0)
    t = (p - lo) / np.maximum(hi - lo, 1e-300)
    rgb = 0.08 + 0.84 * t[:, [0, 1, 2]]
    return np.round(255 * rgb).astype(np.uint8)


def scalar_colors(values, cmap: str = "viridis") -> np.ndarray:
    import matplotlib

    v = np.asarray(values, dtype=np.float64)
    lo, hi = float(v.min()), float(v.max())
    t = np.full_like(v, 0.5) if hi <= lo else (v - lo) / (hi - lo)
    rgba = matplotlib.colormaps[cmap](t)
    return np.round(255 * rgba[:, :3]).astype(np.uint8)


def label_colors(labels) -> np.ndarray:
    """A categorical palette: tab20 for up to 20 labels, golden-ratio hues beyond."""
    import matplotlib
    from matplotlib.colors import hsv_to_rgb

    uniq, inv = np.unique(np.asarray(labels), return_inverse=True)
    if len(uniq) <= 20:
        pal = np.asarray(matplotlib.colormaps["tab20"].colors)[: len(uniq)]
    else:
        h = (np.arange(len(uniq)) * 0.6180339887) % 1.0
        s = 0.55 + 0.35 * ((np.arange(len(uniq)) // 3) % 2)
        pal = hsv_to_rgb(np.stack([h, s, np.full_like(h, 0.9)], axis=1))
    return np.round(255 * pal[inv.reshape(-1)]).astype(np.uint8)


# ----------------------------------------------------------------------------- PLY


def ply_bytes(verts, faces, colors, comment: str = "fmatch") -> bytes:
    """Binary little-endian PLY with float xyz, uchar red/green/blue and int triangle lists."""
    verts = np.asarray(verts)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    colors = np.asarray(colors, dtype=np.uint8)
    if colors.shape != (len(verts), 3):
        raise ValueError("one RGB colour per vertex is needed")
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"comment {comment}\n"
        f"element vertex {len(verts)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        f"element face {len(faces)}\n"
        "property list uchar int vertex_indices\n"
        "end_header\n"
    ).encode("ascii")
    vdt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                    ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    va = np.empty(len(verts), vdt)
    va["x"], va["y"], va["z"] = verts[:, 0], verts[:, 1], verts[:, 2]
    va["red"], va["green"], va["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    fdt = np.dtype([("n", "u1"), ("v", "<i4", (3,))])
    fa = np.empty(len(faces), fdt)
    fa["n"] = 3
    fa["v"] = faces
    return header + va.tobytes() + fa.tobytes()


# ----------------------------------------------------------------------------- rendering


def _draw(ax, verts, faces, colors, R, rng):
    from matplotlib.collections import PolyCollection

    p = (np.asarray(verts, np.float64) - np.asarray(verts, np.float64).mean(axis=0)) @ R
    # screen x = horizontal, y = vertical; with R right-handed the viewer sits on -depth
    x, y, z = p[:, 1], p[:, 0], -p[:, 2]
    col = np.asarray(colors, np.float64) / 255.0
    if len(faces) == 0:
        order = np.argsort(z)
        ax.scatter(x[order], y[order], c=col[order], s=2, linewidths=0)
    else:
        f = np.asarray(faces)
        if len(f) > MAX_RENDER_FACES:
            f = f[np.sort(rng.choice(len(f), MAX_RENDER_FACES, replace=False))]
        tri = p[f]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        shade = 0.35 + 0.65 * np.abs(n[:, 2])
        fc = np.clip(col[f].mean(axis=1) * shade[:, None], 0, 1)
        order = np.argsort(z[f].mean(axis=1))    # far to near
        polys = np.stack([x[f], y[f]], axis=-1)[order]
        pc = PolyCollection(polys, facecolors=fc[order], edgecolors=fc[order], linewidths=0.15,
                            antialiaseds=False)
        ax.add_collection(pc)
    pad = 0.03 * max(np.ptp(x), np.ptp(y))
    ax.set_xlim(x.min() - pad, x.max() + pad)
    ax.set_ylim(y.min() - pad, y.max() + pad)
    ax.set_aspect("equal")
    ax.axis("off")


def view_frame(*vert_sets) -> np.ndarray:
    """Rotation (columns: vertical, horizontal, depth) shared by the shapes, snapped to world axes.

    The axes are the principal axes of the shapes' summed covariance, replaced by
    the nearest world axes (datasets are usually axis-aligned, so upright shapes
    stay upright); vertical is the longest one.
    """
    cov = sum(np.cov((np.asarray(v, np.float64) - np.mean(v, axis=0)).T) for v in vert_sets)
    _, vec = np.linalg.eigh(cov + 1e-18 * np.eye(3))
    vec = np.abs(vec[:, ::-1])
    R = np.zeros((3, 3))
    free = [0, 1, 2]
    for j in range(2):
        k = max(free, key=lambda i: vec[i, j])
        free.remove(k)
        R[k, j] = 1.0
    R[:, 2] = np.cross(R[:, 0], R[:, 1])
    return R


def render_pair_png(verts_a, faces_a, colors_a, verts_b, faces_b, colors_b,
                    title_a: str = "A", title_b: str = "B") -> bytes:
    """PNG (bytes): A then B, each seen from the front and from the side (same frame for both)."""
    from matplotlib.figure import Figure

    R = view_frame(verts_a, verts_b)
    side = R[:, [0, 2, 1]] * np.array([1.0, 1.0, -1.0])   # turned 90 degrees about the vertical
    rng = np.random.default_rng(0)
    fig = Figure(figsize=(14, 6), dpi=100)
    panels = [(verts_a, faces_a, colors_a, R, title_a), (verts_a, faces_a, colors_a, side, "(turned 90°)"),
              (verts_b, faces_b, colors_b, R, title_b), (verts_b, faces_b, colors_b, side, "(turned 90°)")]
    for i, (v, f, c, rot, t) in enumerate(panels):
        ax = fig.add_subplot(1, 4, i + 1)
        _draw(ax, v, f, c, rot, rng)
        ax.set_title(t, fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


# ----------------------------------------------------------------------------- the command


def transfer(path_a, path_b, corr_path, out_dir, scalar_path=None, labels_path=None,
             png=False, cmap="viridis") -> list:
    """Validate everything, then write the outputs; returns the written paths.

    Files in ``out_dir``: ``b_<stemB>.ply`` (B in its colours), ``a_<stemA>.ply``
    (A coloured through the map), with --scalar/--labels ``a_<stemA>_scalar.txt``
    / ``a_<stemA>_labels.txt`` (the values pulled back to A's vertices), with png
    ``pair.png``. Nothing is written when an input is invalid.
    """
    from ..errors import InputError
    from ..io.map_files import read_labels, read_map, read_scalars, write_bytes_atomic
    from ..io.mesh import load_mesh

    if scalar_path is not None and labels_path is not None:
        raise InputError("give either a scalar file or a label file, not both")
    ma, mb = load_mesh(path_a), load_mesh(path_b)
    p2p = read_map(corr_path, n_source=ma.n_original, n_target=mb.n_original, source_name=str(path_a))
    va, fa = original_arrays(ma)
    vb, fb = original_arrays(mb)
    sa = os.path.splitext(os.path.basename(os.fspath(path_a)))[0]
    sb = os.path.splitext(os.path.basename(os.fspath(path_b)))[0]
    if sa == sb:
        sa, sb = sa + "_A", sb + "_B"
    outputs = []   # (path, bytes), built completely before anything is written
    if scalar_path is not None:
        vals = read_scalars(scalar_path, mb.n_original, of=str(path_b))
        cb = scalar_colors(vals, cmap)
        outputs.append((f"a_{sa}_scalar.txt", "".join(f"{x:.9g}\n" for x in vals[p2p]).encode()))
    elif labels_path is not None:
        lab = read_labels(labels_path, mb.n_original, of=str(path_b))
        cb = label_colors(lab)
        outputs.append((f"a_{sa}_labels.txt", "".join(f"{int(x)}\n" for x in lab[p2p]).encode()))
    else:
        cb = reference_colors(vb)
    ca = cb[p2p]
    outputs.insert(0, (f"a_{sa}.ply", ply_bytes(va, fa, ca, comment=f"fmatch: {sa} coloured through the map")))
    outputs.insert(0, (f"b_{sb}.ply", ply_bytes(vb, fb, cb, comment=f"fmatch: {sb} reference colours")))
    if png:
        outputs.append(("pair.png", render_pair_png(va, fa, ca, vb, fb, cb,
                                                    f"A: {sa} (through the map)", f"B: {sb}")))
    written = []
    try:
        for name, data in outputs:
            p = os.path.join(out_dir, name)
            write_bytes_atomic(p, data)
            written.append(p)
    except BaseException:
        for p in written:  # all or nothing
            if os.path.exists(p):
                os.unlink(p)
        raise
    return written
