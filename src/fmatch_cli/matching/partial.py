"""A partial A: detection, its rigid placement on B, and the anchored map of its largest piece
(docs/partial.md).

Direction: p2p_ab (n_a,) gives for each vertex of A a vertex of B; maps index cleaned
vertices. Points are float64 (n, 3) rows in B's unit-area frame (file_frame_of).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from ..fmaps import confidence
from ..fmaps.maps import p2p_to_fmap, zoomout
from ..geometry.graphs import edge_graph
from ..geometry.rigid import map_starts, position_starts, register_part, turn_starts
from ..settings import DEFAULTS, ConfidenceSettings, PartialSettings
from .anchors import anchored_map, distortion_of, placed_piece, spread_map
from .network_map import network_p2p


def looks_partial(mesh_a, area_ratio: float, threshold: float = DEFAULTS.partial.area_ratio,
                  min_boundary: float = DEFAULTS.partial.min_boundary) -> bool:
    """Whether A looks like a part of B: less than `threshold` of B's area and, for a mesh, an
    open surface whose longest boundary loop is at least min_boundary times the square root of
    its area (Mesh.longest_boundary). A closed A with less area is the same kind of shape at
    another scale, and so is one with only a scan's small holes."""
    return area_ratio < threshold and (mesh_a.is_point_cloud or mesh_a.longest_boundary >= min_boundary)


def mesh_area(mesh, scale: float | None = None) -> float:
    """Surface area in the file's units: the triangles' area for a mesh; for a point cloud the
    total lumped mass of its point-cloud Laplacian (robust-laplacian's tangent Delaunay
    triangles, an estimate of the area the points sample), so that a point cloud and a mesh
    compare. scale: the spectral unit-area scale of the shape (SpectralShape.scale, whose
    square is 1 / that mass), which saves building the Laplacian again."""
    from ..io.mesh import face_areas
    from ..spectral.basis import laplacian

    if not mesh.is_point_cloud:
        return float(face_areas(mesh.vertices, mesh.faces).sum())
    if scale is not None:
        return float(1.0 / scale ** 2)
    return float(laplacian(mesh.vertices, mesh.faces)[1].sum())


def file_frame_of(shape_a, shape_b) -> np.ndarray:
    """(n_a, 3) float64 A's vertices in B's unit-area frame: the files' coordinates, centred and
    scaled as B's (spectral.normalise), so that A and B in one frame and units stay so."""
    x = shape_a.vertices.astype(np.float64) / shape_a.scale + shape_a.centre
    return (x - shape_b.centre) * shape_b.scale


def map_distortions(shape_a, shape_b, maps, sources: int = DEFAULTS.partial.distortion_sources,
                    partial: bool = False, neighbours: int = DEFAULTS.partial.graph_neighbours) -> list[float]:
    """Each map p2p_ab's (cleaned vertices) geodesic distortion (anchors.distortion_of), from the
    same `sources` farthest points of A: two full shapes each in its own unit-area frame, a
    partial A in B's (file_frame_of)."""
    X_a = file_frame_of(shape_a, shape_b) if partial else shape_a.vertices.astype(np.float64)
    G_a = edge_graph(X_a, shape_a.faces, neighbours)
    G_b = edge_graph(shape_b.vertices.astype(np.float64), shape_b.faces, neighbours)
    distortion_ab = distortion_of(X_a, G_a, G_b, sources)
    return [distortion_ab(p2p) for p2p in maps]


def placed(shape_a, shape_b, p2p_ab: np.ndarray, info: dict, cfg: PartialSettings = DEFAULTS.partial, *,
           scoring: tuple[ConfidenceSettings, float]):
    """(fit, anchored): the rigid.RigidFit that places A (file_frame_of) on B (rigid.register_part
    from the map p2p_ab's starts, the cube's rotations only where these leave A off B, and the
    cube's turns at cfg.rigid_positions places over B where the rotations do too), or None where
    its residual is not below cfg.rigid_residual; then (fit None) the anchored map of
    anchored_part from the same starts (scoring passed on), or None. info["rigid"] says what
    happened."""
    X_a, X_b = file_frame_of(shape_a, shape_b), shape_b.vertices.astype(np.float64)
    starts, turns = map_starts(X_a, X_b, p2p_ab, shape_a.mass), turn_starts(X_a, X_b, p2p_ab)
    places = (position_starts(X_a, X_b, cfg.rigid_positions),) if cfg.rigid_positions else ()
    fit = register_part(X_a, X_b, starts, more=(turns, *places), enough=cfg.rigid_enough, rounds=cfg.rigid_rounds)
    used = fit.residual < cfg.rigid_residual
    info["rigid"] = dict(residual=round(fit.residual, 4), start=fit.start, used=bool(used))
    if used:
        return fit, None
    if not cfg.anchored:
        return None, None
    return None, anchored_part(X_a, X_b, dict(starts, **turns), shape_a, shape_b, p2p_ab, info, cfg, scoring=scoring)


def anchored_part(X_a, X_b, starts: dict, shape_a, shape_b, p2p_ab: np.ndarray, info: dict,
                  cfg: PartialSettings = DEFAULTS.partial, *, scoring: tuple[ConfidenceSettings, float]):
    """(n_a,) the anchored map (anchors.anchored_map) of a partial A (points X_a in B's frame, B's
    X_b) that the rigid registration did not place, from A's largest piece placed on B
    (register_part trimmed to cfg.anchored_keep, from every one of the rigid registration's
    starts), where its geodesic distortion is below cfg.anchored_distortion times p2p_ab's and it
    turns over less than cfg.anchored_orientation of A; a kept map is matched again from
    cfg.anchored_spread anchors spread over all of A (anchors.spread_map) and smoothed
    (smoothed), and with cfg.anchored_confidence kept only where the part's confidence
    (confidence.partial_score with scoring = (the matcher's confidence settings, A's area over
    B's)) of it is at least p2p_ab's; else None. The piece's fit is
    searched again from cfg.anchored_positions places over B, and that fit's map replaces the
    first where its residual and its distortion are both lower. info["anchored"] says what
    happened."""
    G_a = edge_graph(X_a, shape_a.faces, cfg.graph_neighbours)
    G_b = edge_graph(X_b, shape_b.faces, cfg.graph_neighbours)
    distortion_ab = distortion_of(X_a, G_a, G_b, cfg.distortion_sources)
    trim = dict(keep=cfg.anchored_keep, share=cfg.anchored_share, rounds=cfg.rigid_rounds)
    fit = register_part(X_a, X_b, starts, **trim)
    anchored, about = anchored_map(X_a, fit, G_a, G_b, cfg)
    distortion = distortion_ab(anchored)
    search = "starts"
    if cfg.anchored_positions:
        other = register_part(X_a, X_b, position_starts(X_a, X_b, cfg.anchored_positions), **trim)
        if other.residual < fit.residual:
            moved, moved_about = anchored_map(X_a, other, G_a, G_b, cfg)
            moved_distortion = distortion_ab(moved)
            if moved_distortion < distortion:
                fit, anchored, about, distortion, search = other, moved, moved_about, moved_distortion, "positions"
    before = distortion_ab(p2p_ab)
    turned = confidence.orientation(X_a, shape_a.faces, X_b, shape_b.faces, anchored)
    used = distortion < cfg.anchored_distortion * before and (turned is None or turned < cfg.anchored_orientation)
    spread, scores = 0, {}
    if used:
        anchored, spread = spread_map(X_a, anchored, G_a, G_b, keep=placed_piece(fit, G_a, cfg.piece_distance),
                                      spread=cfg.anchored_spread, cfg=cfg)
        anchored = smoothed(anchored, shape_a, shape_b, cfg.anchored_zoom)
        if cfg.anchored_confidence:  # the part's confidence of each map (confidence.partial_score)
            conf, ratio = scoring
            scores = {key: round(confidence.partial_score(confidence.partial_residuals(
                shape_a, shape_b, p2p, ratio, d, conf.k_ortho), conf), 4)
                for key, p2p, d in (("confidence", anchored, distortion_ab(anchored)),
                                    ("confidence_before", p2p_ab, before))}
            used = scores["confidence"] >= scores["confidence_before"]
    info["anchored"] = dict(about, search=search, residual=round(fit.residual, 4), spread=spread,
                            distortion=round(distortion, 4), distortion_before=round(before, 4),
                            orientation=None if turned is None else round(turned, 4), **scores, used=bool(used))
    return anchored if used else None


def smoothed(p2p_ab: np.ndarray, shape_a, shape_b, zoom=DEFAULTS.partial.anchored_zoom) -> np.ndarray:
    """p2p_ab (cleaned vertices) through one-way ZoomOut over zoom = (k0, k1) eigenfunctions:
    the anchored map's per-vertex noise (graph distances are coarse) smoothed."""
    (k0, k1), k_max = zoom, min(shape_a.evecs.shape[1], shape_b.evecs.shape[1])
    evecs_a, evecs_b, evecs_trans_a = (torch.as_tensor(np.asarray(x, dtype=np.float32))
                                       for x in (shape_a.evecs, shape_b.evecs, shape_a.evecs_trans))
    k0, k1 = min(k0, k_max), min(k1, k_max)
    C_ba = p2p_to_fmap(torch.as_tensor(p2p_ab), evecs_trans_a[:k0], evecs_b[:, :k0])
    p2p, _ = zoomout(C_ba, evecs_a, evecs_b, evecs_trans_a, k1, step=10,
                     faces_b=shape_b.faces if len(shape_b.faces) else None)
    return p2p.numpy()


def as_map(p2p_ab: np.ndarray, shape_a, shape_b, C_ba):
    """(p2p_ab, C_ba) tensors of the point map p2p_ab (cleaned vertices), C_ba of C_ba's size."""
    p2p = torch.as_tensor(p2p_ab, dtype=torch.int64)
    k_a, k_b = C_ba.shape
    C = p2p_to_fmap(p2p, torch.as_tensor(shape_a.evecs_trans[:k_a]), torch.as_tensor(shape_b.evecs[:, :k_b]))
    return p2p.to(C_ba.device), C.to(device=C_ba.device, dtype=C_ba.dtype)


def rigid_rematch(F_a, F_b, ops_a, ops_b, shape_a, shape_b, mesh_a, mesh_b, p2p_ab, C_ba, opts: dict,
                  info: dict, cfg: PartialSettings = DEFAULTS.partial, *,
                  scoring: tuple[ConfidenceSettings, float]):
    """(p2p_ab, C_ba) of a partial A: where the rigid registration places A on B (placed), the
    map searched again with A's placed coordinates (in the frame ops_b.xyz is in) weighing
    cfg.rigid_weight; else the anchored map where it is kept (anchored_part); else the map as it
    is. opts: network_p2p's options of the first map; scoring: (confidence settings, A's area over
    B's) for anchored_part's choice."""
    fit, anchored = placed(shape_a, shape_b, p2p_ab.cpu().numpy(), info, cfg, scoring=scoring)
    if fit is None:
        return (p2p_ab, C_ba) if anchored is None else as_map(anchored, shape_a, shape_b, C_ba)
    moved_a = fit.apply(file_frame_of(shape_a, shape_b))
    to_ops = np.linalg.lstsq(shape_b.vertices.astype(np.float64), ops_b.xyz.cpu().double().numpy(),
                             rcond=None)[0]  # B's pose frame, if any
    moved = dataclasses.replace(ops_a, xyz=torch.as_tensor(moved_a @ to_ops, dtype=ops_a.xyz.dtype,
                                                           device=ops_a.xyz.device))
    again = dict(opts, coord_weight=cfg.rigid_weight, coord_shift=False, aligned=True, deform=[])
    p2p_ab, C_ba, _ = network_p2p(F_a, F_b, moved, ops_b, mesh_b.faces, faces_a=mesh_a.faces, **again)
    return p2p_ab, C_ba
