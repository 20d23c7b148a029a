"""How far to trust a point map: cheap residuals of the map fmatch wrote, and a score in [0, 1].

Direction: p2p_ab (n_a,) gives for each vertex of A a vertex of B; p2p_ba (n_b,) the other way,
when the match computed it. All inputs are the cleaned shapes' (unit-area coordinates, vertex
areas), so the residuals do not depend on the user's units.

Residuals (each 0 for an isometry matched exactly, larger when the map is worse):
- orthogonality: ||C^T C - I||_F / sqrt(k) for C_ba = Phi_a^+ Pi_ab Phi_b on the first k
  eigenfunctions (an area-preserving map of an isometry has an orthogonal functional map);
- area: the total variation between A's vertex areas carried to B by the map and B's own,
  in [0, 1] (a map that piles a region onto a small part of B, and leaves the rest uncovered);
- bijectivity: the area-weighted mean distance (unit-area A) from a vertex of A to where
  p2p_ba sends its image back (the two directions disagree where the map is wrong);
- orientation: the share of A's area whose triangles land on B turned over (a left/right
  mirrored map is an isometry too, and only this residual sees it); None for point clouds.

The score is a logistic model of the log residuals with an offset per shipped model (the
animal model's good maps have larger residuals than the human model's), fitted on validation
pairs of training shapes and of shapes remade from them (docs/confidence.md): the chance that
the map's mean geodesic error is below settings.ConfidenceSettings.good_error (x100, unit area).

A partial A (r times B's area) has no orthogonal functional map, nor B's whole area to cover,
so its map is scored by a model of its own (partial_score, fitted on posed parts of training
shapes) on four residuals (partial_residuals): slanted (||r C C^T - D||_F / sqrt(k), C's rows
beyond the first r k empty and the others orthonormal over r), area excess (A's area piled
onto B beyond B's own, the uncovered rest no error), orientation, and the geodesic distortion.
"""
from __future__ import annotations

import math

import numpy as np

from ..settings import DEFAULTS, ConfidenceSettings
from ..spectral.basis import partial_count, vertex_normals

NAMES = ("orthogonality", "area", "bijectivity", "orientation")  # the residuals, in the model's order
PARTIAL_NAMES = ("slanted", "excess", "orientation", "distortion")  # a partial A's (partial_residuals)
_S = DEFAULTS.confidence  # the fitted model and its threshold: settings.ConfidenceSettings
LOW_CONFIDENCE = _S.low  # the default warning threshold (settings: confidence.low)


def orthogonality(evecs_a, mass_a, evecs_b, p2p_ab, k: int = _S.k_ortho) -> float:
    """||C^T C - I||_F / sqrt(k), C_ba (k, k) = Phi_a^T M_a Phi_b[p2p_ab] (M-orthonormal bases)."""
    k = int(min(k, evecs_a.shape[1], evecs_b.shape[1]))
    C = (evecs_a[:, :k] * mass_a[:, None]).T @ evecs_b[p2p_ab, :k]
    return float(np.linalg.norm(C.T @ C - np.eye(k)) / math.sqrt(k))


def area_distortion(mass_a, mass_b, p2p_ab) -> float:
    """Total variation in [0, 1] between A's area pushed to B through p2p_ab and B's area."""
    pushed = np.bincount(p2p_ab, weights=mass_a / mass_a.sum(), minlength=mass_b.shape[0])
    return float(0.5 * np.abs(pushed - mass_b / mass_b.sum()).sum())


def bijectivity(xyz_a, mass_a, p2p_ab, p2p_ba) -> float:
    """Area-weighted mean |x_a[p2p_ba[p2p_ab[i]]] - x_a[i]| over A (unit-area coordinates)."""
    back = p2p_ba[p2p_ab]
    d = np.linalg.norm(xyz_a[back] - xyz_a, axis=1)
    return float((mass_a * d).sum() / mass_a.sum())


def orientation(xyz_a, faces_a, xyz_b, faces_b, p2p_ab) -> float | None:
    """Share of A's area (over triangles whose image is not degenerate) whose image triangle
    on B faces against B's surface normal there; None without faces on either shape."""
    if len(faces_a) == 0 or len(faces_b) == 0:
        return None
    normals_b = vertex_normals(xyz_b, faces_b)
    fa = np.asarray(faces_a)
    area_a = 0.5 * np.linalg.norm(np.cross(xyz_a[fa[:, 1]] - xyz_a[fa[:, 0]], xyz_a[fa[:, 2]] - xyz_a[fa[:, 0]]), axis=1)
    img = p2p_ab[fa]                                                   # (m, 3) vertices of B
    n_img = np.cross(xyz_b[img[:, 1]] - xyz_b[img[:, 0]], xyz_b[img[:, 2]] - xyz_b[img[:, 0]])
    side = (n_img * normals_b[img].sum(1)).sum(1)
    proper = (img[:, 0] != img[:, 1]) & (img[:, 1] != img[:, 2]) & (img[:, 0] != img[:, 2])
    total = area_a[proper].sum()
    if total <= 0:
        return 1.0  # every triangle collapsed: nothing of A's orientation survives
    return float(area_a[proper & (side < 0)].sum() / total)


def residuals(xyz_a, faces_a, mass_a, evecs_a, xyz_b, faces_b, mass_b, evecs_b, p2p_ab, p2p_ba=None,
              k_ortho: int = _S.k_ortho) -> dict:
    """All four residuals of the map p2p_ab (and p2p_ba when given; else bijectivity is None)."""
    p2p_ab = np.asarray(p2p_ab, dtype=np.int64)
    return dict(orthogonality=orthogonality(evecs_a, mass_a, evecs_b, p2p_ab, k_ortho),
                area=area_distortion(mass_a, mass_b, p2p_ab),
                bijectivity=None if p2p_ba is None else bijectivity(xyz_a, mass_a, p2p_ab, np.asarray(p2p_ba)),
                orientation=orientation(xyz_a, faces_a, xyz_b, faces_b, p2p_ab))


def slanted(evecs_a, mass_a, evecs_b, p2p_ab, area_ratio: float, k: int = _S.k_ortho) -> float:
    """||r C C^T - D||_F / sqrt(k) for a part A of r = area_ratio times B's area, each in its own
    unit-area frame: C_ba (k, k) = Phi_a^T M_a Phi_b[p2p_ab], D = diag(1 on the first
    partial_count(k, r), 0 beyond). B's eigenfunctions restricted to where A lands span A's
    first r k (the slanted diagonal), each of A's of squared norm 1 / r there."""
    k = int(min(k, evecs_a.shape[1], evecs_b.shape[1]))
    C = (evecs_a[:, :k] * mass_a[:, None]).T @ evecs_b[p2p_ab, :k]
    D = np.zeros(k)
    D[:partial_count(k, area_ratio)] = 1.0
    return float(np.linalg.norm(area_ratio * (C @ C.T) - np.diag(D)) / math.sqrt(k))


def area_excess(mass_a, mass_b, p2p_ab, area_ratio: float) -> float:
    """Share in [0, 1] of a part A's area carried by p2p_ab onto B beyond B's own area there
    (over area_ratio): 0 where A lands spread like B's surface, 1 - r where it piles onto one
    vertex. The uncovered rest of B is no error for a part."""
    pushed = np.bincount(p2p_ab, weights=mass_a / mass_a.sum(), minlength=mass_b.shape[0])
    return float(np.maximum(pushed - mass_b / (mass_b.sum() * area_ratio), 0.0).sum())


def partial_residuals(shape_a, shape_b, p2p_ab, area_ratio: float, distortion: float | None = None,
                      k_ortho: int = _S.k_ortho) -> dict:
    """Residuals of a partial A's map p2p_ab (cleaned vertices) onto B, both
    spectral.SpectralShape, in PARTIAL_NAMES' order: slanted, area excess, orientation and the
    geodesic distortion given (matching.partial.map_distortions; None: missing)."""
    p2p_ab = np.asarray(p2p_ab, dtype=np.int64)
    return dict(slanted=slanted(shape_a.evecs, shape_a.mass, shape_b.evecs, p2p_ab, area_ratio, k_ortho),
                excess=area_excess(shape_a.mass, shape_b.mass, p2p_ab, area_ratio),
                orientation=orientation(shape_a.vertices, shape_a.faces, shape_b.vertices, shape_b.faces, p2p_ab),
                distortion=distortion)


def partial_features(res: dict, cfg: ConfidenceSettings = _S) -> np.ndarray:
    """partial_score's inputs, in PARTIAL_NAMES' order: log(residual + floor), the orientation's
    log-odds (a share of A: a mirrored map turns over nearly all of it, so a flip weighs as much
    as the other residuals together), cfg.partial["typical"] where a residual is missing."""
    p = cfg.partial
    v = {n: p["typical"][n] if res.get(n) is None else res[n] for n in PARTIAL_NAMES}
    f = p["floors"]
    return np.array([math.log((v[n] + f[n]) / (1.0 - v[n] + f[n])) if n == "orientation" else math.log(v[n] + f[n])
                     for n in PARTIAL_NAMES])


def partial_score(res: dict, cfg: ConfidenceSettings = _S, model: str | None = None) -> float:
    """A partial map's confidence in [0, 1] from partial_residuals: cfg.partial's logistic model
    of partial_features, with the offset of `model` (cfg.partial["offsets"]; others none)."""
    p = cfg.partial
    w = np.array([p["weights"][n] for n in PARTIAL_NAMES])
    z = p["intercept"] + p["offsets"].get(model, 0.0) + float(partial_features(res, cfg) @ w)
    return float(1.0 / (1.0 + math.exp(-max(min(z, 50.0), -50.0))))


def part_confidence(shape_a, shape_b, p2p_ab, area_ratio: float, distortion: float | None = None,
                    cfg: ConfidenceSettings = _S, model: str | None = None) -> dict:
    """info entries for a partial A's map p2p_ab (cleaned vertices) onto B, as map_confidence:
    confidence (partial_score) and the raw residuals (partial_residuals)."""
    res = partial_residuals(shape_a, shape_b, p2p_ab, area_ratio, distortion, cfg.k_ortho)
    return dict(confidence=round(partial_score(res, cfg, model), 4),
                residuals={n: None if v is None else round(v, 5) for n, v in res.items()})


def features(res: dict, cfg: ConfidenceSettings = _S) -> np.ndarray:
    """The logistic model's inputs: log(residual + floor), cfg.typical where a residual is missing
    (no p2p_ba, a point cloud: the value a good map typically has)."""
    return np.array([math.log((cfg.typical[n] if res.get(n) is None else res[n]) + cfg.floors[n]) for n in NAMES])


def shape_residuals(shape_a, shape_b, p2p_ab, p2p_ba=None) -> dict:
    """residuals of the map p2p_ab (p2p_ba) between two spectral.SpectralShape (cleaned vertices)."""
    return residuals(shape_a.vertices, shape_a.faces, shape_a.mass, shape_a.evecs, shape_b.vertices,
                     shape_b.faces, shape_b.mass, shape_b.evecs, p2p_ab, p2p_ba)


def score(res: dict, intercept: float | None = None, weights=None, cfg: ConfidenceSettings = _S,
          model: str | None = None, offsets: dict | None = None) -> float:
    """Confidence in [0, 1] from residuals (the logistic model of cfg; weights, in NAMES' order,
    intercept and offsets replace its fit where given). model: the shipped model's name, or
    "zoomout", whose offset (cfg.offsets) is added; any other model takes none."""
    w = np.array([cfg.weights[n] for n in NAMES] if weights is None else weights, dtype=np.float64)
    offset = (cfg.offsets if offsets is None else offsets).get(model, 0.0)
    z = (cfg.intercept if intercept is None else intercept) + offset + float(features(res, cfg) @ w)
    return float(1.0 / (1.0 + math.exp(-max(min(z, 50.0), -50.0))))


def map_confidence(shape_a, shape_b, p2p_ab, p2p_ba=None, cfg: ConfidenceSettings = _S,
                   model: str | None = None) -> dict:
    """info entries for the map p2p_ab (cleaned vertices; p2p_ba when computed) between two
    spectral.SpectralShape made by `model` (score): confidence in [0, 1] and the raw residuals."""
    res = residuals(shape_a.vertices, shape_a.faces, shape_a.mass, shape_a.evecs, shape_b.vertices,
                    shape_b.faces, shape_b.mass, shape_b.evecs, p2p_ab, p2p_ba, k_ortho=cfg.k_ortho)
    return dict(confidence=round(score(res, cfg=cfg, model=model), 4),
                residuals={n: None if v is None else round(v, 5) for n, v in res.items()})


def low_confidence_warning(info: dict, low: float = LOW_CONFIDENCE) -> str:
    """The one stderr line fmatch match prints for a map below `low` (info: MatchResult.info)."""
    res = info.get("residuals", {})
    worst = ", ".join(f"{n} {v:.3g}" for n, v in res.items() if v is not None)
    return (f"fmatch: warning: low confidence in this map ({info['confidence']:.2f} < {low}): "
            f"parts of A are probably matched to the wrong region of B (residuals: {worst}; docs/confidence.md)")
