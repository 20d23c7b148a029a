"""A map as one self-contained HTML page: both shapes side by side in WebGL (three.js).

The page shows B in the reference colours of `fmatch transfer` and A coloured
through the map A -> B (vertex i of A takes the colour of vertex ``p2p_ab[i]`` of
B), a checkerboard mode (B's principal-frame coordinates carried to A through the
map, checkered per pixel, so stretching and tearing show), and with ground truth
a heat map of the per-vertex geodesic error on A (the errors of `evaluate`,
embedded as float64, so the page's mean is the mean `fmatch eval` prints).
Clicking a vertex of A marks its match on B (and with a map B -> A the reverse).

Everything the page needs is inside the file: the vendored three.js build
(web/three.module.min.js, loaded from a Blob URL) and the meshes as base64 typed
arrays, so it opens from file:// with no network. Shapes above `DISPLAY_VERTICES`
vertices are decimated for display only; each display vertex keeps the
original vertex it stands for, so clicks report original vertex ids.
"""
from __future__ import annotations

import base64
import html
import json
import os
import re
from dataclasses import dataclass
from importlib import resources

import numpy as np

DISPLAY_VERTICES = 50_000    # per shape; above it the shape is decimated for display
CHECKS = 14                  # checkerboard cells along B's longest principal axis
ERROR_MAX_X100 = 10.0        # heat map colour bar top (x100, unit area); larger errors saturate
HEAT_CMAP = "YlOrRd"
NO_GT_RGB = (150, 150, 150)  # vertices of A without ground truth, in the heat map
THREE_FILE = "fmatch-three-0.170.0.js"   # shared copy of three.js beside dataset pages


@dataclass
class DisplayMesh:
    """A shape as drawn: float32 vertices, faces, and ``orig`` (display vertex -> original vertex)."""

    verts: np.ndarray
    faces: np.ndarray
    orig: np.ndarray
    n_original: int

    @property
    def decimated(self) -> bool:
        return len(self.verts) < self.n_original

    def nearest_display(self, verts_original) -> np.ndarray:
        """For each original vertex (n_original, 3 positions), the display vertex standing for it."""
        if not self.decimated:
            return np.arange(self.n_original)
        from scipy.spatial import cKDTree

        return cKDTree(self.verts).query(np.asarray(verts_original, np.float64))[1]


# ----------------------------------------------------------------------------- display meshes


def _cluster(verts, limit):
    """Grid vertex clustering (fallback where edge-collapse decimation fails): (first, inv) with
    ``first`` one vertex per occupied cell (at most ``limit`` cells) and ``inv`` each vertex's cell."""
    lo = verts.min(axis=0)
    cell = max(float(np.ptp(verts, axis=0).max()), 1e-300) / np.sqrt(limit)
    while True:
        key = np.floor((verts - lo) / cell).astype(np.int64)
        _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
        if len(first) <= limit:
            return first, inv.reshape(-1)
        cell *= 1.25


def _edge_manifold(faces) -> bool:
    """Every edge has at most two faces (what libigl's edge collapse assumes)."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return bool(counts.max() <= 2)


def display_mesh(verts, faces, limit: int = DISPLAY_VERTICES) -> DisplayMesh:
    """The mesh as drawn: itself up to ``limit`` vertices, else decimated (libigl edge collapse,
    grid clustering where that fails, a random subset for a point cloud)."""
    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    n = len(verts)
    if n <= limit:
        return DisplayMesh(verts.astype(np.float32), faces, np.arange(n), n)
    if len(faces) == 0:
        keep = np.sort(np.random.default_rng(0).choice(n, limit, replace=False))
        return DisplayMesh(verts[keep].astype(np.float32), faces, keep, n)
    used = np.unique(faces)
    try:
        if not _edge_manifold(faces):
            raise ValueError("edge collapse needs an edge-manifold mesh")
        import igl

        # about two faces per vertex on a closed surface
        U, G, _, I = igl.decimate(verts, np.ascontiguousarray(faces, dtype=np.int32), int(2 * limit))[:4]
        U, G, I = np.asarray(U), np.asarray(G, np.int64), np.asarray(I, np.int64)
        if len(U) == 0 or len(U) > 1.2 * limit or len(G) == 0:
            raise ValueError("decimation did not reach the target")
        return DisplayMesh(U.astype(np.float32), G, I, n)
    except Exception:  # non-manifold input and the like: cluster instead
        first, inv = _cluster(verts[used], limit)
        remap = np.full(n, -1, np.int64)
        remap[used] = inv
        f = remap[faces]
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
        f = np.unique(f, axis=0)
        return DisplayMesh(verts[used][first].astype(np.float32), f, used[first], n)


# ----------------------------------------------------------------------------- colours


def checker_coords(verts_b) -> np.ndarray:
    """(n, 3) float32: B's coordinates in its principal frame, in cells of the checkerboard."""
    from .transfer import principal_frame

    c, R = principal_frame(verts_b)
    p = (np.asarray(verts_b, np.float64) - c) @ R
    extent = float(np.ptp(p[:, 0])) or 1.0
    return (p * (CHECKS / extent)).astype(np.float32)


def vertex_errors(errors, gt_a, n_a) -> np.ndarray:
    """Per vertex of A (n_a,), the mean error of its ground-truth pairs; NaN where it has none."""
    gt_a = np.asarray(gt_a, np.int64)
    cnt = np.bincount(gt_a, minlength=n_a).astype(np.float64)
    tot = np.bincount(gt_a, weights=np.asarray(errors, np.float64), minlength=n_a)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0, tot / np.maximum(cnt, 1), np.nan)


def fill_nearest(values, verts) -> np.ndarray:
    """NaN entries take the value of the nearest vertex (in space) that has one."""
    values = np.array(values, np.float64)
    have = np.isfinite(values)
    if have.all() or not have.any():
        return values
    from scipy.spatial import cKDTree

    idx = np.flatnonzero(have)
    values[~have] = values[idx[cKDTree(verts[idx]).query(verts[~have])[1]]]
    return values


def heat_colors(err_vertex, vmax_x100: float = ERROR_MAX_X100) -> np.ndarray:
    """uint8 (n, 3) heat map of per-vertex errors on [0, vmax_x100 / 100]; NaN in grey."""
    import matplotlib

    e = np.asarray(err_vertex, np.float64)
    t = np.clip(np.nan_to_num(e, nan=0.0) * 100.0 / vmax_x100, 0.0, 1.0)
    rgb = np.round(255 * matplotlib.colormaps[HEAT_CMAP](t)[:, :3]).astype(np.uint8)
    rgb[~np.isfinite(e)] = NO_GT_RGB
    return rgb


def colour_bar_css(n: int = 16) -> str:
    """CSS linear-gradient of the heat map colormap, bottom (0) to top (max)."""
    import matplotlib

    cm = matplotlib.colormaps[HEAT_CMAP]
    stops = ", ".join("#%02x%02x%02x" % tuple(int(round(255 * x)) for x in cm(t)[:3])
                      for t in np.linspace(0, 1, n))
    return f"linear-gradient(to top, {stops})"


# ----------------------------------------------------------------------------- the page


def _b64(arr, dtype) -> str:
    return base64.b64encode(np.ascontiguousarray(arr, dtype=dtype).tobytes()).decode("ascii")


def _shape_payload(dm: DisplayMesh, rgb, coords, name) -> dict:
    n = len(dm.verts)
    out = {"name": name, "n": n, "n_original": dm.n_original, "decimated": dm.decimated,
           "positions": _b64(dm.verts, "<f4"), "rgb": _b64(rgb[dm.orig], "u1"),
           "coords": _b64(coords[dm.orig], "<f4"),
           "index_type": "u16" if n < 65536 else "u32"}
    out["faces"] = _b64(dm.faces, "<u2" if n < 65536 else "<u4")
    out["n_faces"] = int(len(dm.faces))
    if dm.decimated:
        out["orig"] = _b64(dm.orig, "<i4")
    return out


def _map_payload(p2p, dm_src: DisplayMesh, dm_tgt: DisplayMesh, verts_tgt) -> dict:
    """Per display vertex of the source: its original target vertex and (where the target is
    decimated) the display vertex marking it."""
    tgt = np.asarray(p2p, np.int64)[dm_src.orig]
    out = {"target": _b64(tgt, "<i4")}
    if dm_tgt.decimated:
        out["target_display"] = _b64(dm_tgt.nearest_display(verts_tgt)[tgt], "<i4")
    return out


def page_data(verts_a, faces_a, verts_b, faces_b, p2p_ab, p2p_ba=None, errors=None, gt_a=None,
              name_a="A", name_b="B", title=None, limit=DISPLAY_VERTICES, index_href=None,
              vmax_x100=ERROR_MAX_X100) -> dict:
    """Everything the page embeds, from shapes in the users' file numbering.

    p2p_ab: (n_a,) vertices of B (the map A -> B); p2p_ba: optional (n_b,) vertices
    of A; errors, gt_a: per ground-truth pair errors (unit area, as `evaluate`)
    and the vertex of A of each pair.
    """
    from .transfer import reference_colors, view_frame

    verts_a, verts_b = np.asarray(verts_a, np.float64), np.asarray(verts_b, np.float64)
    p2p_ab = np.asarray(p2p_ab, np.int64)
    dm_a, dm_b = display_mesh(verts_a, faces_a, limit), display_mesh(verts_b, faces_b, limit)
    rgb_b = reference_colors(verts_b)          # the colouring of `fmatch transfer`
    coords_b = checker_coords(verts_b)
    a = _shape_payload(dm_a, rgb_b[p2p_ab], coords_b[p2p_ab], name_a)
    b = _shape_payload(dm_b, rgb_b, coords_b, name_b)
    a["map"] = _map_payload(p2p_ab, dm_a, dm_b, verts_b)
    if p2p_ba is not None:
        b["map"] = _map_payload(np.asarray(p2p_ba, np.int64), dm_b, dm_a, verts_a)
    if errors is not None:
        ev = vertex_errors(errors, gt_a, len(verts_a))
        covered = float(np.isfinite(ev).mean())
        ev = fill_nearest(ev, verts_a)   # the heat map only; the mean is over the pairs themselves
        a["heat"] = _b64(heat_colors(ev, vmax_x100)[dm_a.orig], "u1")
    R = view_frame(verts_a, verts_b)   # columns: vertical, horizontal, depth (as the PNG of transfer)
    data = {"a": a, "b": b, "up": R[:, 0].tolist(), "right": R[:, 1].tolist(), "depth": R[:, 2].tolist(),
            "title": title or f"{name_a} \u2192 {name_b}", "index_href": index_href,
            "display_limit": int(limit)}
    if errors is not None:
        data["errors"] = {"values": _b64(np.asarray(errors, np.float64), "<f8"), "n": int(len(errors)),
                          "covered": covered,
                          "vmax_x100": float(vmax_x100), "bar": colour_bar_css()}
    return data


def _web(name) -> str:
    return resources.files("fmatch_cli").joinpath("outputs", "web", name).read_text(encoding="utf-8")


def _script_safe(text: str) -> str:
    """Text that may sit inside a <script> element: no closing tag, no comment opener."""
    return text.replace("</", "<\\/").replace("<!--", "<\\!--")


def render_html(data: dict, three_src: str | None = None) -> str:
    """The page: the template with the data and three.js inlined (or, with ``three_src`` a file
    name, three.js read from that classic script beside the page)."""
    if three_src is None:
        three = _web("three.module.min.js")
        if "</script" in three.lower() or "<!--" in three:
            raise RuntimeError("the vendored three.js cannot be inlined in a <script> element")
        three_tag = f'<script type="text/plain" id="three-src">{three}</script>'
    else:
        three_tag = f'<script src="{html.escape(three_src)}"></script>'
    parts = {"TITLE": html.escape(data["title"]), "THREE": three_tag,
             "DATA": _script_safe(json.dumps(data, separators=(",", ":"))),
             "VIEWER": _script_safe(_web("viewer.js"))}
    # one pass, so that nothing inserted is scanned for placeholders again
    return re.sub(r"%(TITLE|THREE|DATA|VIEWER)%", lambda m: parts[m.group(1)], _web("view.html"))


def three_classic_script() -> str:
    """three.js as a classic script that hands its source to the pages (file:// forbids module files)."""
    return "window.FMATCH_THREE_SRC = " + json.dumps(_web("three.module.min.js")) + ";\n"


def write_page(path, data: dict, three_src: str | None = None) -> None:
    from ..io.map_files import write_text_atomic

    write_text_atomic(path, render_html(data, three_src))


# ----------------------------------------------------------------------------- from files


def pair_page(mesh_a, mesh_b, p2p_ab, p2p_ba=None, result=None, gt_a=None, **kw) -> dict:
    """page_data from two loaded `Mesh` values (errors from an `evaluate.PairResult`)."""
    from .transfer import original_arrays

    va, fa = original_arrays(mesh_a)
    vb, fb = original_arrays(mesh_b)
    errors = None if result is None else result.errors
    return page_data(va, fa, vb, fb, p2p_ab, p2p_ba, errors=errors, gt_a=gt_a, **kw)


def view_files(path_a, path_b, corr, out, map_ba=None, gt_a=None, gt_b=None, identity=False,
               geodesic="dijkstra", limit=DISPLAY_VERTICES, title=None, vmax_x100=ERROR_MAX_X100) -> dict:
    """`fmatch view`: validate the inputs, write the page; returns a summary."""
    from .. import evaluate as ev
    from ..io.map_files import check_writable, read_map
    from ..io.mesh import load_mesh

    check_writable(out)
    ma, mb = load_mesh(path_a), load_mesh(path_b)
    p2p = read_map(corr, n_source=ma.n_original, n_target=mb.n_original, source_name=str(path_a))
    p2p_ba = None
    if map_ba:
        p2p_ba = read_map(map_ba, n_source=mb.n_original, n_target=ma.n_original, source_name=str(path_b))
    result = ga = None
    if identity or gt_a:
        ga, gb = ev.load_ground_truth(ma, mb, gt_a, gt_b, identity=identity)
        result = ev.evaluate_pair(ma, mb, p2p, ga, gb, geo=ev.mesh_geodesics(mb, geodesic),
                                  a_name=ev.shape_stem(path_a), b_name=ev.shape_stem(path_b))
    data = pair_page(ma, mb, p2p, p2p_ba, result, ga, name_a=ev.shape_stem(path_a),
                     name_b=ev.shape_stem(path_b), title=title, limit=limit, vmax_x100=vmax_x100)
    write_page(out, data)
    info = {"out": os.fspath(out), "warnings": ma.warnings + mb.warnings,
            "decimated": data["a"]["decimated"] or data["b"]["decimated"]}
    if result is not None:
        info["mean_error_x100"] = result.summary()["mean_error_x100"]
    return info


def dataset_pages(data_dir, results, pred_dir, out_dir, limit=DISPLAY_VERTICES,
                  on_page=None) -> str:
    """One page per evaluated pair of `evaluate.evaluate_dataset` plus ``index.html``, the pairs
    sorted by mean error (worst first; failed pairs last). Returns the index path.

    The pages share one copy of three.js (`THREE_FILE`) in ``out_dir``.
    """
    from ..evaluate import load_dataset_shape
    from ..io.map_files import find_prediction, pair_output_name, read_map, write_text_atomic

    os.makedirs(out_dir, exist_ok=True)
    write_text_atomic(os.path.join(out_dir, THREE_FILE), three_classic_script())
    shapes = {}
    rows = []
    for r in results:
        if not r.ok:
            rows.append((r, None))
            continue
        for name in (r.a, r.b):
            if name not in shapes:
                shapes[name] = load_dataset_shape(data_dir, name)
        (ma, gta), (mb, _) = shapes[r.a], shapes[r.b]
        p2p = read_map(find_prediction(pred_dir, r.a, r.b), n_source=ma.n_original, n_target=mb.n_original,
                       source_name=r.a)
        ba = find_prediction(pred_dir, r.b, r.a)
        p2p_ba = read_map(ba, n_source=mb.n_original, n_target=ma.n_original, source_name=r.b) if ba else None
        page = pair_output_name(r.a, r.b, ".html")
        data = pair_page(ma, mb, p2p, p2p_ba, r, gta, name_a=r.a, name_b=r.b, limit=limit,
                         index_href="index.html")
        write_page(os.path.join(out_dir, page), data, three_src=THREE_FILE)
        rows.append((r, page))
        if on_page:
            on_page(r)
    index = os.path.join(out_dir, "index.html")
    write_text_atomic(index, index_html(rows))
    return index


def index_html(rows) -> str:
    """The index page: one row per pair (result, page file or None), worst mean error first."""
    ok = sorted([x for x in rows if x[0].ok], key=lambda x: -x[0].summary()["mean_error_x100"])
    bad = [x for x in rows if not x[0].ok]
    means = [r.summary()["mean_error_x100"] for r, _ in ok]
    lines = []
    for rank, (r, page) in enumerate(ok, 1):
        s = r.summary()
        lines.append(f'<tr><td>{rank}</td><td><a href="{html.escape(page)}">{html.escape(r.a)} \u2192 '
                     f'{html.escape(r.b)}</a></td><td>{s["mean_error_x100"]:.2f}</td>'
                     f'<td>{s["median_error_x100"]:.2f}</td><td>{s["max_error_x100"]:.2f}</td>'
                     f'<td>{s["auc"]:.3f}</td></tr>')
    for r, _ in bad:
        lines.append(f'<tr class="failed"><td>-</td><td>{html.escape(r.a)} \u2192 {html.escape(r.b)}</td>'
                     f'<td colspan="4">{html.escape(r.error)}</td></tr>')
    head = (f"{len(ok)} of {len(rows)} pairs evaluated"
            + (f", mean geodesic error x100 {np.mean(means):.2f}" if means else ""))
    parts = {"HEAD": html.escape(head), "ROWS": "\n".join(lines)}
    return re.sub(r"%(HEAD|ROWS)%", lambda m: parts[m.group(1)], _web("index.html"))


__all__ = ["DisplayMesh", "dataset_pages", "display_mesh", "page_data", "render_html", "view_files",
           "write_page"]
