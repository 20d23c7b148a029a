"""Evaluation of maps against ground truth: mean geodesic error, PCK curve, AUC.

The measure of the literature (METHOD.md section 7): for ground-truth pairs
(x_k, y_k), ``err_k = d_B(T(x_k), y_k) / sqrt(area(B))``; the mean is reported
x100. Geodesics are Dijkstra distances on B's edge graph (edge weight =
Euclidean edge length, as URSSM's evaluation) or, on request, exact polyhedral
geodesics (``igl.exact_geodesic``, much slower: one call per source vertex).

Distances are only ever computed from the ground-truth vertices of B that are
needed (``GeodesicDistances``), in chunks, never as an all-pairs matrix.
"""
from __future__ import annotations

import hashlib
import os
import warnings
import zipfile
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError
from .geometry.graphs import edge_graph
from .io.mesh import face_areas

N_PCK_STEPS = 40
PCK_MAX = 0.1
GEODESIC_METHODS = ("dijkstra", "exact")
_GEO_FORMAT = 1
_CHUNK_BYTES = 64 << 20     # scratch memory of one Dijkstra chunk (float64 rows)
_KEEP_BYTES = 1 << 30       # rows kept in memory for reuse across pairs (float32)


# ----------------------------------------------------------------------------- geometry


def geodesic_cache_key(verts, faces, method: str) -> str:
    h = hashlib.sha256()
    h.update(f"fmatch-geodesic-v{_GEO_FORMAT};{method};".encode())
    h.update(np.ascontiguousarray(verts, dtype=np.float64).tobytes())
    h.update(b"|")
    h.update(np.ascontiguousarray(faces, dtype=np.int64).tobytes())
    return h.hexdigest()[:40]


class GeodesicDistances:
    """Geodesic distances on one mesh from chosen source vertices, computed once and kept.

    ``from_sources(idx)`` -> float32 (len(idx), n) rows (unnormalised distances);
    ``between(src, tgt)`` -> d(src_k, tgt_k) for paired arrays, chunked so that a
    large source set never needs a full matrix. Rows are kept in memory up to
    ``keep_bytes``; with ``cache_dir`` they are also stored on disk (one atomic
    .npz per mesh and method, keyed by the geometry, holding the sources computed
    so far). ``on_progress(done, total)`` is called while rows are computed.
    """

    def __init__(self, verts, faces, method: str = "dijkstra", cache_dir: str | None = None,
                 keep_bytes: int = _KEEP_BYTES, on_progress=None):
        if method not in GEODESIC_METHODS:
            raise ValueError(f"unknown geodesic method {method!r} (use {', '.join(GEODESIC_METHODS)})")
        self.verts = np.ascontiguousarray(verts, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or len(self.faces) == 0:
            raise InputError("geodesic distances need a triangle mesh (the mesh has no faces)")
        self.n = len(self.verts)
        self.method = method
        self.cache_dir = cache_dir
        self.keep_bytes = keep_bytes
        self.on_progress = on_progress
        self._graph = None
        self._src = np.zeros(0, np.int64)           # sorted sources with stored rows
        self._rows = np.zeros((0, self.n), np.float32)
        self._disk_loaded = False
        self.area = float(face_areas(self.verts, self.faces).sum())

    # -- computing rows

    @property
    def graph(self):
        if self._graph is None:
            self._graph = edge_graph(self.verts, self.faces)
        return self._graph

    def _compute(self, src: np.ndarray) -> np.ndarray:
        """float32 (len(src), n) distances, in chunks, reporting progress."""
        out = np.empty((len(src), self.n), np.float32)
        if self.method == "dijkstra":
            from scipy.sparse.csgraph import dijkstra

            step = max(1, _CHUNK_BYTES // (8 * self.n))
            for i in range(0, len(src), step):
                out[i:i + step] = dijkstra(self.graph, directed=False, indices=src[i:i + step])
                if self.on_progress:
                    self.on_progress(min(i + step, len(src)), len(src))
        else:
            import igl

            empty = np.zeros(0, np.int64)
            targets = np.arange(self.n, dtype=np.int64)
            for i, s in enumerate(src):
                out[i] = igl.exact_geodesic(self.verts, self.faces, np.array([s], np.int64), empty,
                                            targets, empty)
                if self.on_progress:
                    self.on_progress(i + 1, len(src))
        return out

    def _check_idx(self, idx):
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.n):
            raise IndexError(f"vertex index out of range [0, {self.n - 1}]")
        return idx

    def _lookup(self, idx):
        """Positions of idx in the stored rows (-1 where missing)."""
        if len(self._src) == 0:
            return np.full(len(idx), -1)
        pos = np.searchsorted(self._src, idx)
        pos = np.minimum(pos, len(self._src) - 1)
        return np.where(self._src[pos] == idx, pos, -1)

    def _store(self, src, rows):
        allsrc = np.concatenate([self._src, src])
        order = np.argsort(allsrc, kind="stable")
        self._src = allsrc[order]
        self._rows = np.concatenate([self._rows, rows])[order]

    # -- disk cache

    def _cache_path(self):
        return os.path.join(self.cache_dir, "geodesic",
                            geodesic_cache_key(self.verts, self.faces, self.method) + ".npz")

    def _load_disk(self):
        self._disk_loaded = True
        if not self.cache_dir:
            return
        path = self._cache_path()
        if not os.path.exists(path):
            return
        try:
            with np.load(path, allow_pickle=False) as z:
                if int(z["format_version"]) != _GEO_FORMAT:
                    raise ValueError("other format version")
                src, rows = z["sources"].astype(np.int64), z["rows"].astype(np.float32)
            if rows.shape != (len(src), self.n) or (len(src) and (src.min() < 0 or src.max() >= self.n)):
                raise ValueError("inconsistent shapes")
            if len(np.unique(src)) != len(src):
                raise ValueError("repeated sources")
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            warnings.warn(f"geodesic cache entry {os.path.basename(path)} is corrupt "
                          f"({type(exc).__name__}); recomputing")
            return
        fresh = self._lookup(src) < 0
        if fresh.any():
            self._store(src[fresh], rows[fresh])

    def _save_disk(self):
        if not self.cache_dir:
            return
        from .spectral.cache import save_npz_atomic

        try:
            save_npz_atomic(self._cache_path(), {"sources": self._src, "rows": self._rows,
                                                 "format_version": np.array(_GEO_FORMAT)})
        except InputError as exc:
            warnings.warn(f"cannot write geodesic cache in {self.cache_dir} ({exc}); continuing")

    # -- public

    def from_sources(self, idx) -> np.ndarray:
        """float32 (len(idx), n) geodesic distances from each vertex of idx (kept for reuse)."""
        idx = self._check_idx(idx)
        if not self._disk_loaded:
            self._load_disk()
        uniq = np.unique(idx)
        missing = uniq[self._lookup(uniq) < 0]
        if len(missing):
            self._store(missing, self._compute(missing))
            self._save_disk()
        return self._rows[self._lookup(idx)]

    def between(self, src, tgt) -> np.ndarray:
        """float64 d(src[k], tgt[k]) for paired index arrays (unnormalised)."""
        src = self._check_idx(src)
        tgt = self._check_idx(tgt)
        if len(src) != len(tgt):
            raise ValueError("src and tgt must have the same length")
        if not self._disk_loaded:
            self._load_disk()
        same = src == tgt
        if same.any():   # d(x, x) = 0: only the other pairs need distances
            out = np.zeros(len(src), np.float64)
            if not same.all():
                out[~same] = self.between(src[~same], tgt[~same])
            return out
        uniq = np.unique(src)
        missing = uniq[self._lookup(uniq) < 0]
        if len(missing):
            # Distances are symmetric: start from whichever side needs fewer new rows.
            ut = np.unique(tgt)
            missing_t = ut[self._lookup(ut) < 0]
            if len(missing_t) < len(missing):
                src, tgt, missing = tgt, src, missing_t
        if (len(self._src) + len(missing)) * self.n * 4 <= self.keep_bytes or self.cache_dir:
            self.from_sources(missing)
            return self._rows[self._lookup(src), tgt].astype(np.float64)
        # Too many sources to keep: compute in chunks and gather.
        out = np.empty(len(src), np.float64)
        have = self._lookup(src)
        out[have >= 0] = self._rows[have[have >= 0], tgt[have >= 0]]
        todo = np.flatnonzero(have < 0)
        order = todo[np.argsort(src[todo], kind="stable")]
        step = max(1, _CHUNK_BYTES // (8 * self.n))
        starts = np.searchsorted(src[order], missing)
        for i in range(0, len(missing), step):
            chunk = missing[i:i + step]
            rows = self._compute(chunk)
            lo = starts[i]
            hi = starts[i + step] if i + step < len(missing) else len(order)
            sel = order[lo:hi]
            out[sel] = rows[np.searchsorted(chunk, src[sel]), tgt[sel]]
        return out


# ----------------------------------------------------------------------------- errors, PCK, AUC


def _validate_pairs(p2p_ab, gt_a, gt_b, n_b):
    p2p = np.asarray(p2p_ab, dtype=np.int64).reshape(-1)
    gt_a = np.asarray(gt_a, dtype=np.int64).reshape(-1)
    gt_b = np.asarray(gt_b, dtype=np.int64).reshape(-1)
    if len(gt_a) != len(gt_b):
        raise InputError(f"ground truth lists differ in length ({len(gt_a)} on A, {len(gt_b)} on B); "
                         "line k of both lists must be the same point")
    if len(gt_a) == 0:
        raise InputError("ground truth is empty")
    if gt_a.min() < 0 or gt_a.max() >= len(p2p):
        raise InputError(f"ground truth on A indexes vertex {int(gt_a.max())} but the map has "
                         f"{len(p2p)} entries (one per vertex of A)")
    if gt_b.min() < 0 or gt_b.max() >= n_b:
        raise InputError(f"ground truth on B indexes vertex {int(gt_b.max())} but B has {n_b} vertices")
    if p2p.min() < 0 or p2p.max() >= n_b:
        raise InputError(f"map entry out of range (B has {n_b} vertices)")
    return p2p, gt_a, gt_b


def geodesic_errors(verts_b, faces_b, p2p_ab, gt_a, gt_b, method: str = "dijkstra",
                    geo: GeodesicDistances | None = None) -> np.ndarray:
    """Per ground-truth pair error ``d_B(p2p_ab[gt_a[k]], gt_b[k]) / sqrt(area(B))``.

    verts_b, faces_b: the target mesh; p2p_ab: map A -> B (one entry per vertex of
    A); gt_a, gt_b: 0-based corresponding vertex lists. ``geo`` reuses the
    distances of an earlier call on the same B (then verts_b/faces_b may be None).
    Distances are computed from the unique vertices of gt_b only. Pairs on
    different connected components (infinite distance) get the largest finite
    distance from their source vertex, with a warning.
    """
    if geo is None:
        geo = GeodesicDistances(verts_b, faces_b, method=method)
    p2p, gt_a, gt_b = _validate_pairs(p2p_ab, gt_a, gt_b, geo.n)
    d = geo.between(gt_b, p2p[gt_a])
    inf = ~np.isfinite(d)
    if inf.any():
        warnings.warn(f"{int(inf.sum())} ground-truth pairs lie on different connected pieces of B; "
                      "their error is set to the largest finite distance from the ground-truth vertex")
        for s in np.unique(gt_b[inf]):
            row = geo.from_sources([s])[0]
            d[inf & (gt_b == s)] = float(row[np.isfinite(row)].max())
    return d / np.sqrt(geo.area)


def pck_curve(errors, thresholds=None):
    """(thresholds, pck): fraction of errors <= t; default 40 thresholds in [0, 0.1]."""
    errors = np.asarray(errors, dtype=np.float64).reshape(-1)
    if thresholds is None:
        thresholds = np.linspace(0.0, PCK_MAX, N_PCK_STEPS)
    thresholds = np.asarray(thresholds, dtype=np.float64)
    if errors.size == 0:
        return thresholds, np.zeros_like(thresholds)
    srt = np.sort(errors)
    pck = np.searchsorted(srt, thresholds, side="right") / len(srt)
    return thresholds, pck


def _trapezoid(y, x):
    f = getattr(np, "trapezoid", None) or np.trapz
    return float(f(y, x))


def auc(x, pck=None, thresholds=None) -> float:
    """Area under the PCK curve by the trapezoid rule, normalised so a perfect map scores 1.

    ``auc(thresholds, pck)`` from a curve, or ``auc(errors)`` / ``auc(errors,
    thresholds=t)`` straight from per-pair errors.
    """
    if pck is None:
        thr, pck = pck_curve(x, thresholds)
    else:
        thr = np.asarray(x, dtype=np.float64)
        pck = np.asarray(pck, dtype=np.float64)
    span = float(thr[-1] - thr[0])
    if span <= 0:
        return float(pck[-1])
    return _trapezoid(pck, thr) / span


# ----------------------------------------------------------------------------- results


@dataclass
class PairResult:
    a: str
    b: str
    errors: np.ndarray = field(repr=False, default=None)
    error: str = ""           # failure message (dataset mode), empty when evaluated

    @property
    def ok(self):
        return not self.error

    def summary(self) -> dict:
        if not self.ok:
            return {"a": self.a, "b": self.b, "error": self.error}
        e = self.errors
        return {"a": self.a, "b": self.b, "n_gt": int(len(e)),
                "mean_error_x100": float(100 * e.mean()), "median_error_x100": float(100 * np.median(e)),
                "max_error_x100": float(100 * e.max()), "auc": auc(e)}


def summarise(results) -> dict:
    """Over evaluated pairs: mean of the per-pair means, median and AUC of the pooled errors."""
    ok = [r for r in results if r.ok]
    out = {"n_pairs": len(results), "n_evaluated": len(ok), "n_failed": len(results) - len(ok)}
    if not ok:
        return out
    pooled = np.concatenate([r.errors for r in ok])
    thr, pck = pck_curve(pooled)
    out.update({"mean_error_x100": float(np.mean([100 * r.errors.mean() for r in ok])),
                "median_error_x100": float(100 * np.median(pooled)),
                "auc": auc(thr, pck),
                "pck": {"thresholds": thr.tolist(), "values": pck.tolist()}})
    return out


def write_csv(path, results) -> None:
    import csv
    import io

    from .io.map_files import write_text_atomic

    cols = ["a", "b", "n_gt", "mean_error_x100", "median_error_x100", "max_error_x100", "auc", "error"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for r in results:
        row = r.summary()
        w.writerow({c: (f"{row[c]:.6g}" if isinstance(row.get(c), float) else row.get(c, ""))
                    for c in cols})
    write_text_atomic(path, buf.getvalue())


def plot_pck(path, curves, title: str = "PCK") -> None:
    """curves: list of (label, thresholds, pck). PNG written atomically."""
    import io

    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    from .io.map_files import write_bytes_atomic

    fig = Figure(figsize=(5, 4), dpi=120)
    ax = fig.add_subplot(111)
    for label, thr, pck in curves:
        ax.plot(thr, 100 * np.asarray(pck), lw=2, label=f"{label} (AUC {auc(thr, pck):.3f})")
    ax.set_xlabel("geodesic error (unit-area shape)")
    ax.set_ylabel("% correspondences")
    ax.set_xlim(0, max(float(c[1][-1]) for c in curves) if curves else PCK_MAX)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.set_title(title)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    write_bytes_atomic(path, buf.getvalue())


# ----------------------------------------------------------------------------- loading inputs


def raw_triangles(path) -> np.ndarray:
    """Faces of a mesh file exactly as stored (file order, before any cleaning)."""
    from .io import mesh as meshmod

    ext = os.path.splitext(path)[1].lower()
    if ext == ".off":
        _, polys = meshmod.read_off(path)
    elif ext == ".obj":
        _, polys = meshmod.read_obj(path)
    else:
        _, polys = meshmod.read_ply(path) if ext == ".ply" else meshmod.read_stl(path)
    polys = list(polys)
    if not polys or any(len(p) != 3 for p in polys):
        raise InputError(f"{path}: .baryc_gt ground truth needs a triangle mesh (face indices refer to it)")
    return np.asarray(polys, dtype=np.int64)


def load_ground_truth(mesh_a, mesh_b, gt_a_path=None, gt_b_path=None, identity=False):
    """(gt_a, gt_b) 0-based original vertex indices of A and B.

    identity: vertex i of A <-> vertex i of B (same vertex count needed).
    gt_a_path ``.baryc_gt``: A is a partial shape of the full B; gt is (i, corner
    of largest weight) for every vertex i of A, gt_b_path must be absent.
    Otherwise both vertex lists (``.vts`` 1-based, ``.txt``/``.npy`` 0-based).
    """
    from .io.map_files import baryc_to_vertices, read_baryc_gt, read_vertex_list

    na, nb = mesh_a.n_original, mesh_b.n_original
    if identity:
        if na != nb:
            raise InputError(f"identity ground truth needs the same vertex count ({na} on A, {nb} on B)")
        return np.arange(na), np.arange(nb)
    if gt_a_path is None:
        raise InputError("no ground truth given")
    if str(gt_a_path).lower().endswith(".baryc_gt"):
        faces_full = raw_triangles(mesh_b.path)
        face, w = read_baryc_gt(gt_a_path, n_partial=na, n_faces_full=len(faces_full))
        return np.arange(na), baryc_to_vertices(faces_full, face, w)
    if gt_b_path is None:
        raise InputError("ground truth on B is missing (--gt-b), needed with a vertex list on A")
    gt_a = read_vertex_list(gt_a_path, n_vertices=na)
    gt_b = read_vertex_list(gt_b_path, n_vertices=nb)
    if len(gt_a) != len(gt_b):
        raise InputError(f"{gt_a_path} has {len(gt_a)} entries but {gt_b_path} has {len(gt_b)} "
                         "(line k of both must be the same point)")
    return gt_a, gt_b


def mesh_geodesics(mesh_b, method="dijkstra", cache_dir=None, on_progress=None) -> GeodesicDistances:
    """GeodesicDistances on the cleaned mesh of a `Mesh` (see `evaluate_pair`)."""
    if mesh_b.is_point_cloud:
        raise InputError(f"{mesh_b.path}: geodesic evaluation needs a triangle mesh, not a point cloud")
    return GeodesicDistances(mesh_b.vertices, mesh_b.faces, method=method, cache_dir=cache_dir,
                             on_progress=on_progress)


def evaluate_pair(mesh_a, mesh_b, p2p_ab, gt_a, gt_b, geo: GeodesicDistances, a_name="A", b_name="B") -> PairResult:
    """Errors of a map between two loaded `Mesh` values (indices in the users' file order);
    geo: distances on B (`mesh_geodesics(mesh_b)`), shared by the pairs into B."""
    p2p = np.asarray(p2p_ab, dtype=np.int64)
    if len(p2p) != mesh_a.n_original:
        raise InputError(f"map has {len(p2p)} entries but A has {mesh_a.n_original} vertices")
    tc = mesh_b.to_cleaned
    if p2p.min() < 0 or p2p.max() >= len(tc):
        raise InputError(f"map entry out of range (B has {len(tc)} vertices)")
    gt_b = np.asarray(gt_b, dtype=np.int64)
    if gt_b.min() < 0 or gt_b.max() >= len(tc):
        raise InputError(f"ground truth on B out of range (B has {len(tc)} vertices)")
    errors = geodesic_errors(None, None, tc[p2p], gt_a, tc[gt_b], geo=geo)
    return PairResult(a=a_name, b=b_name, errors=errors)


def shape_stem(path) -> str:
    return os.path.splitext(os.path.basename(os.fspath(path)))[0]


def load_dataset_shape(data_dir, name):
    """(Mesh, gt 0-based) of ``data_dir/off/<name>.off`` and ``data_dir/corres/<name>.vts``."""
    from .io.map_files import read_vertex_list
    from .io.mesh import load_mesh

    m = load_mesh(os.path.join(data_dir, "off", name + ".off"))
    return m, read_vertex_list(os.path.join(data_dir, "corres", name + ".vts"), n_vertices=m.n_original)


def evaluate_dataset(data_dir, pairs, pred_dir, method="dijkstra", cache_dir=None,
                     on_pair=None) -> list:
    """Evaluate ``pred_dir/<a>__<b>.txt|.npy`` for each (a, b) of ``pairs``.

    Layout: ``data_dir/off/<name>.off`` and ``data_dir/corres/<name>.vts``. Pairs are
    processed grouped by target shape, so each shape's distances (from its unique
    ground-truth vertices) are computed once and shared by all its pairs; the
    results come back in the order of ``pairs``. A missing or invalid prediction
    fails only its pair (``PairResult.error``). ``on_pair(result)`` after each pair.
    """
    from .io.map_files import find_prediction, read_map

    shapes = {}

    def shape(name):
        if name not in shapes:
            try:
                shapes[name] = (*load_dataset_shape(data_dir, name), None)
            except InputError as exc:
                shapes[name] = (None, None, str(exc))
        return shapes[name]

    results = [None] * len(pairs)
    order = sorted(range(len(pairs)), key=lambda i: (pairs[i][1], i))
    geo_for, geo = None, None
    for i in order:
        a, b = pairs[i]
        try:
            ma, gta, erra = shape(a)
            mb, gtb, errb = shape(b)
            if erra or errb:
                raise InputError(erra or errb)
            if len(gta) != len(gtb):
                raise InputError(f"ground truth of {a} has {len(gta)} entries but that of {b} has {len(gtb)}")
            pred = find_prediction(pred_dir, a, b)
            if pred is None:
                from .io.map_files import pair_output_name

                raise InputError(f"no prediction {os.path.join(pred_dir, pair_output_name(a, b, '.txt'))} "
                                 "(or .npy)")
            p2p = read_map(pred, n_source=ma.n_original, n_target=mb.n_original, source_name=a)
            if geo_for != b:
                geo = None  # free the previous shape's rows first
                geo = mesh_geodesics(mb, method, cache_dir=cache_dir)
                geo_for = b
                src = np.unique(mb.to_cleaned[gtb])
                if len(src) * geo.n * 4 <= geo.keep_bytes:
                    geo.from_sources(src)   # once per target shape, shared by its pairs
            results[i] = evaluate_pair(ma, mb, p2p, gta, gtb, geo=geo, a_name=a, b_name=b)
        except InputError as exc:
            results[i] = PairResult(a=a, b=b, error=str(exc))
        if on_pair:
            on_pair(results[i])
    return results


__all__ = ["GeodesicDistances", "PairResult", "auc", "edge_graph", "evaluate_dataset", "evaluate_pair",
           "geodesic_errors", "load_dataset_shape", "load_ground_truth", "pck_curve", "plot_pck", "summarise",
           "write_csv"]
