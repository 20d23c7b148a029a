"""Training-free functional maps: WKS descriptors, the energy of Ren et al. 2018 (BCICP),
solved with L-BFGS, then refined by ZoomOut.

Direction: the solver returns C_ba (k0, k0), taking coefficients on B to A (maps.py's
convention: p2p_ab is read from C_ba). In the energy B is the source and A the target:

    E(C) = w_desc   / 2 ||C D_b - D_a||^2                       descriptor preservation
         + w_lap    / 2 sum_ij C_ij^2 (lambda_a,i - lambda_b,j)^2 / s   Laplacian commutativity
         + w_dcomm  / 2 sum_f ||C X_b^f - X_a^f C||^2            descriptor commutativity
         + w_orient / 2 sum_f ||C O_b^f - O_a^f C||^2            orientation preservation

D = Phi^+ F (k0, p) are the descriptors' coefficients, X^f = Phi^+ diag(f) Phi the
multiplication by descriptor f, and O^f = Phi^+ (g -> <n, grad f x grad g>) Phi the operator
of Ren et al. 2018: it commutes with the map only where the map keeps the surface's
orientation, which intrinsic descriptors (symmetric under a left/right flip) cannot tell.
s normalises the eigenvalue differences to unit Frobenius norm.

match_shapes solves this for several energies and sizes k0 (STARTS), refines each by ZoomOut
and keeps the map whose residuals (confidence.py) are lowest (start_score): they see what the
energy cannot, a map that is not an isometry or that is mirrored over part of the body.

Everything is plain numpy (float64); the energy and its gradient are closed-form.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.sampling import farthest_points
from ..settings import DEFAULTS, AxiomaticSettings
from ..spectral.basis import wks

_S = DEFAULTS.axiomatic  # every tuned value: settings.AxiomaticSettings


@dataclass(frozen=True)
class Start:
    """One starting map of match_shapes: the energy solved at size k0, with WKS built from
    n_eig eigenpairs (every step-th of the descriptors' energies kept) and the terms' weights."""

    k0: int
    n_eig: int = _S.wks_eigenpairs
    step: int = _S.descriptor_step
    weights: tuple = tuple(_S.weights)
    mask: str = _S.mask

    def describe(self) -> dict:
        return dict(k0=self.k0, wks_eigenpairs=self.n_eig, descriptor_step=self.step, weights=list(self.weights))


def starts_of(cfg: AxiomaticSettings = _S) -> tuple:
    """The starts match_shapes tries, in order: the light and the wide energy at each of
    cfg.start_sizes, then the two mixed ones (light descriptors with the wide weights, wide
    descriptors with the light weights). The wide energy: WKS from more eigenpairs, Laplacian and
    descriptor commutativity ten times as strong; it fails on other pairs than the light one."""
    light = dict(n_eig=cfg.wks_eigenpairs, step=cfg.descriptor_step, weights=tuple(cfg.weights), mask=cfg.mask)
    wide = dict(n_eig=cfg.wide_eigenpairs, step=cfg.wide_step, weights=tuple(cfg.wide_weights), mask=cfg.mask)
    sizes = cfg.start_sizes
    return (tuple(s for k0 in sizes for s in (Start(k0, **light), Start(k0, **wide)))
            + tuple(s for k0 in sizes for s in (Start(k0, **dict(light, weights=wide["weights"])),
                                                Start(k0, **dict(wide, weights=light["weights"])))))


def match_options(cfg: AxiomaticSettings = _S) -> dict:
    """match_shapes' keyword arguments from the settings."""
    return dict(starts=starts_of(cfg), k_final=cfg.k_final, step=cfg.zoom_step, samples=cfg.samples,
                stop_score=cfg.stop_score, min_starts=cfg.min_starts, rezoom_start=cfg.rezoom_start or None,
                rezoom_step=cfg.rezoom_step, start_weights=cfg.start_weights, n_descr=cfg.descriptors,
                iters=cfg.lbfgs_iters)


STARTS = starts_of()


@dataclass
class SpectralData:
    """What the solver needs of one shape (n vertices, k >= k0 eigenpairs), plain numpy.

    evals (k,), evecs (n, k) M-orthonormal, mass (n,); grad_x, grad_y (n, n) sparse tangent
    gradients in the frames of the shape's normals, or None (point cloud: no orientation).
    """

    evals: np.ndarray
    evecs: np.ndarray
    mass: np.ndarray
    grad_x: object = None
    grad_y: object = None

    @property
    def oriented(self) -> bool:
        return self.grad_x is not None


def descriptors(s: SpectralData, n_descr: int = _S.descriptors, step: int = _S.descriptor_step,
                n_eig: int = _S.wks_eigenpairs):
    """(n, p) WKS channels (unit L2(M) norm) from the first n_eig eigenpairs, every step-th kept."""
    d = wks(s.evals, s.evecs, n_descr=n_descr, n_eig=min(n_eig, s.evals.shape[0]), mass=s.mass)
    return d[:, ::step]


def _operators(s: SpectralData, desc: np.ndarray, k0: int, orient: bool):
    """(D (k0, p), X (p, k0, k0), O (p, k0, k0) or None) of one shape."""
    phi = s.evecs[:, :k0].astype(np.float64)
    phi_t = np.ascontiguousarray((phi * s.mass[:, None]).T)       # Phi^+ = Phi^T M
    D = phi_t @ desc
    weighted = lambda f, g: phi_t @ (f.T[:, :, None] * g[None])   # Phi^+ diag(f_p) g, (p, k0, k0)
    X = weighted(desc, phi)
    O = None
    if orient:
        gx_phi, gy_phi = s.grad_x @ phi, s.grad_y @ phi            # (n, k0) gradients of the basis
        fx, fy = s.grad_x @ desc, s.grad_y @ desc                  # (n, p) descriptors' gradients
        # <n, grad f x grad g> = fx gy - fy gx in the tangent frame (bx, by = n x bx)
        O = weighted(fx, gy_phi) - weighted(fy, gx_phi)
    return D, X, O


def _unit(ops_a, ops_b):
    """Scale each pair of operators (X_a^f, X_b^f) to a common unit size: the terms weigh every
    descriptor alike, whatever its energy."""
    s = np.sqrt(0.5 * ((ops_a ** 2).sum((1, 2)) + (ops_b ** 2).sum((1, 2)))) + 1e-30
    return ops_a / s[:, None, None], ops_b / s[:, None, None]


def laplacian_mask(evals_a, evals_b, kind: str = "squared", gamma: float = 0.5) -> np.ndarray:
    """(k_a, k_b) penalty on C_ba[i, j], scaled to unit Frobenius norm: "squared" is
    (lambda_a,i - lambda_b,j)^2; "resolvent" is |R(lambda_a,i) - R(lambda_b,j)|^2 with
    R(l) = 1 / (l^gamma - i) on eigenvalues divided by the largest (Ren et al. 2019), bounded
    where the squared difference grows without end with the eigenvalues."""
    ea, eb = np.asarray(evals_a, np.float64), np.asarray(evals_b, np.float64)
    if kind == "squared":
        mask = (ea[:, None] - eb[None, :]) ** 2
    elif kind == "resolvent":
        top = max(float(np.abs(ea).max()), float(np.abs(eb).max()), 1e-30)
        pa, pb = (np.abs(ea) / top) ** gamma, (np.abs(eb) / top) ** gamma
        re = (pa / (pa ** 2 + 1))[:, None] - (pb / (pb ** 2 + 1))[None, :]
        im = (1 / (pa ** 2 + 1))[:, None] - (1 / (pb ** 2 + 1))[None, :]
        mask = re ** 2 + im ** 2
    else:
        raise ValueError(f"unknown Laplacian mask {kind!r} (squared, resolvent)")
    return mask / (np.linalg.norm(mask) + 1e-30)


def energy_terms(k0, D_a, D_b, X_a, X_b, O_a, O_b, evals_a, evals_b, weights, mask: str = "squared"):
    """The energy's closure: f(c) -> (E, dE/dc) over the flattened C_ba (k0 * k0,)."""
    w_desc, w_lap, w_dcomm, w_orient = weights
    lap = laplacian_mask(evals_a[:k0], evals_b[:k0], mask)
    comm = [(w, P, Q) for w, P, Q in ((w_dcomm, X_b, X_a), (w_orient, O_b, O_a)) if w > 0 and P is not None]

    def f(c):
        C = c.reshape(k0, k0)
        R = C @ D_b - D_a
        E = 0.5 * w_desc * (R * R).sum() + 0.5 * w_lap * (lap * C * C).sum()
        G = w_desc * R @ D_b.T + w_lap * lap * C
        for w, P, Q in comm:  # R_f = C P_f - Q_f C; dE = R_f P_f^T - Q_f^T R_f
            Rf = np.matmul(C[None], P) - np.matmul(Q, C[None])
            E += 0.5 * w * (Rf * Rf).sum()
            G += w * (np.matmul(Rf, P.transpose(0, 2, 1)) - np.matmul(Q.transpose(0, 2, 1), Rf)).sum(0)
        return E, G.ravel()

    return f


def initial_map(s_a: SpectralData, s_b: SpectralData, k0: int) -> np.ndarray:
    """C_ba with only the constant functions matched (their signs taken from the eigenvectors)."""
    C = np.zeros((k0, k0))
    C[0, 0] = np.sign(s_a.evecs[:, 0].sum()) * np.sign(s_b.evecs[:, 0].sum()) or 1.0
    return C


def solve_fmap(s_a: SpectralData, s_b: SpectralData, k0: int = _S.k0, weights=None, n_descr: int = _S.descriptors,
               step: int = _S.descriptor_step, n_eig: int = _S.wks_eigenpairs, iters: int = _S.lbfgs_iters,
               orient: bool = True, mask: str = _S.mask):
    """(C_ba (k0, k0), info dict): the energy's minimiser by L-BFGS-B from initial_map.
    The orientation term is used where both shapes have gradient operators (faces) and orient."""
    from scipy.optimize import fmin_l_bfgs_b

    weights = tuple(weights or _S.weights)
    k0 = int(min(k0, s_a.evals.shape[0], s_b.evals.shape[0]))
    use_orient = bool(orient and weights[3] > 0 and s_a.oriented and s_b.oriented)
    desc_a = descriptors(s_a, n_descr, step, n_eig)
    desc_b = descriptors(s_b, n_descr, step, n_eig)
    D_a, X_a, O_a = _operators(s_a, desc_a, k0, use_orient)
    D_b, X_b, O_b = _operators(s_b, desc_b, k0, use_orient)
    X_a, X_b = _unit(X_a, X_b)
    if use_orient:
        O_a, O_b = _unit(O_a, O_b)
    scale = np.sqrt((D_a ** 2).sum() + (D_b ** 2).sum()) / np.sqrt(2) + 1e-30  # unit-size descriptor term
    f = energy_terms(k0, D_a / scale, D_b / scale, X_a, X_b, O_a, O_b, np.asarray(s_a.evals, np.float64),
                     np.asarray(s_b.evals, np.float64), weights if use_orient else weights[:3] + (0.0,), mask)
    c, E, run = fmin_l_bfgs_b(f, initial_map(s_a, s_b, k0).ravel(), maxiter=iters)
    info = dict(k0=k0, descriptors=int(desc_a.shape[1]), orientation_term=use_orient,
                lbfgs_iterations=int(run["nit"]), energy=float(E))
    return c.reshape(k0, k0), info


def zoomout_sampled(C_ba, evecs_a, evecs_b, sub_a, sub_b, k_final: int, step: int):
    """Bidirectional ZoomOut (Melzi et al. 2019) on vertex samples sub_a (m_a,), sub_b (m_b,):
    C_ba (k0, k0) grows by step to k_final. At each size the maps both ways between the
    samples are the nearest neighbours between Phi_a C_ba and Phi_b (maps.nn_query_both), and
    the next C_ba averages the least-squares fit of each, Phi_a[sub_a] C = Phi_b[p2p_ab] and
    (Phi_b[sub_b] C_ab = Phi_a[p2p_ba])^T, as maps.zoomout_both does at full resolution.
    Returns the (k_final, k_final) C_ba; its full-resolution maps are the caller's."""
    import torch

    from .maps import nn_query_both

    ea = torch.as_tensor(np.ascontiguousarray(evecs_a[sub_a]), dtype=torch.float64)
    eb = torch.as_tensor(np.ascontiguousarray(evecs_b[sub_b]), dtype=torch.float64)
    C = torch.as_tensor(C_ba, dtype=torch.float64)
    k = C.shape[0]
    while k < k_final:
        p2p_ab, p2p_ba = nn_query_both(ea[:, :k] @ C, eb[:, :k])
        k = min(k + step, k_final)
        C = 0.5 * (torch.linalg.lstsq(ea[:, :k], eb[p2p_ab, :k]).solution
                   + torch.linalg.lstsq(eb[:, :k], ea[p2p_ba, :k]).solution.T)
    return C.numpy()


def spectral_data(shape, orient: bool = True) -> SpectralData:
    """SpectralData (float64) of a spectral.SpectralShape; no gradients (no orientation term)
    for a point cloud, whose PCA normals have no consistent side."""
    f64 = lambda a: np.asarray(a, dtype=np.float64)
    oriented = orient and len(shape.faces) > 0
    return SpectralData(f64(shape.evals), f64(shape.evecs), f64(shape.mass),
                        shape.grad_x.astype(np.float64) if oriented else None,
                        shape.grad_y.astype(np.float64) if oriented else None)


def refine(C_ba, s_a: SpectralData, s_b: SpectralData, sub_a, sub_b, k_final: int, step: int):
    """ZoomOut of one starting map (zoomout_sampled), then its full-resolution nearest-neighbour
    maps both ways: (C_ba (k_final, k_final), p2p_ab (n_a,), p2p_ba (n_b,)), numpy."""
    import torch

    from .maps import nn_query_both, spectral_points

    C_ba = zoomout_sampled(C_ba, s_a.evecs, s_b.evecs, sub_a, sub_b, k_final, step)
    t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)
    p2p_ab, p2p_ba = nn_query_both(*spectral_points(t(C_ba), t(s_a.evecs), t(s_b.evecs)))
    return C_ba, p2p_ab.numpy(), p2p_ba.numpy()


def start_score(residuals: dict, weights: dict | None = None) -> float:
    """How match_shapes ranks the maps of one pair's starts (higher: kept), from their
    confidence.residuals: minus the weights-weighted (settings: axiomatic.start_weights) sum of the log residuals, as in the
    confidence's model but weighted for telling a pair's maps apart (docs/axiomatic.md)."""
    from . import confidence

    weights = _S.start_weights if weights is None else weights
    w = np.array([weights[n] for n in confidence.NAMES])
    return -float(confidence.features(residuals) @ w)


def _as_start(spec) -> "Start":
    return spec if isinstance(spec, Start) else Start(int(spec))


def solve_start(s_a: SpectralData, s_b: SpectralData, spec: Start, orient: bool = True, weights=None,
                n_descr: int = _S.descriptors, iters: int = _S.lbfgs_iters):
    """solve_fmap for one Start (weights, when given, replace the spec's): (C_ba (k0, k0), info)."""
    return solve_fmap(s_a, s_b, k0=spec.k0, weights=weights or spec.weights, n_eig=spec.n_eig, step=spec.step,
                      orient=orient, mask=spec.mask, n_descr=n_descr, iters=iters)


def match_shapes(shape_a, shape_b, starts=None, k_final: int = _S.k_final, step: int = _S.zoom_step,
                 samples: int = _S.samples, orient: bool = True, weights=None, transport: bool = True,
                 stop_score: float | None = _S.stop_score, min_starts: int = _S.min_starts,
                 rezoom_start: int | None = _S.rezoom_start, rezoom_step: int = _S.rezoom_step,
                 start_weights: dict | None = None, n_descr: int = _S.descriptors, iters: int = _S.lbfgs_iters,
                 max_targets: int = DEFAULTS.refine.max_targets):
    """(p2p_ab (n_a,), p2p_ba (n_b,), C_ba (k, k), info) for two spectral.SpectralShape.

    starts: Start specs or sizes k0 (an int: one start) [STARTS]. Each start is solved
    (solve_fmap) and refined by ZoomOut both ways on farthest-point samples up to k_final
    (zoomout_sampled); of these maps the one whose full-resolution nearest-neighbour maps have
    the highest start_score is kept. The starts are tried in order and the search stops at the
    first one, from the min_starts-th on, whose score reaches stop_score (None: all are tried).
    weights, when given, replace every start's.
    With transport, the kept map is refined once more at full resolution by Sinkhorn ZoomOut
    (maps.zoomout_both, the maps at every size read from the entropic transport plan) from
    rezoom_start eigenfunctions to k_final by rezoom_step (rezoom_start None, or a shape over
    max_targets vertices: only the final maps are the plan's); without transport (a
    partial A whose area cannot cover all of B) its maps are the nearest neighbours."""
    import torch

    from . import confidence
    from .maps import sinkhorn_maps, spectral_points, zoomout_both

    s_a, s_b = spectral_data(shape_a, orient), spectral_data(shape_b, orient)
    k_final = int(min(k_final, s_a.evals.shape[0], s_b.evals.shape[0]))
    sub_a = farthest_points(shape_a.vertices, samples)
    sub_b = farthest_points(shape_b.vertices, samples)
    starts = STARTS if starts is None else starts
    starts = [_as_start(starts)] if np.isscalar(starts) or isinstance(starts, Start) else [_as_start(k) for k in starts]
    best, tried = None, []
    for n, spec in enumerate(starts):
        C0, info = solve_start(s_a, s_b, spec, orient, weights, n_descr, iters)
        C_ba, p2p_ab, p2p_ba = refine(C0, s_a, s_b, sub_a, sub_b, k_final, step)
        score = None
        if len(starts) > 1:
            res = confidence.shape_residuals(shape_a, shape_b, p2p_ab, p2p_ba)
            score = start_score(res, start_weights)
            tried.append(dict(spec.describe(), score=round(score, 4), confidence=round(confidence.score(res), 4)))
        else:
            tried.append(dict(spec.describe(), score=None, confidence=None))
        if best is None or score > best[0]:
            best = (score, C_ba, p2p_ab, p2p_ba, dict(info, start=n))
        if stop_score is not None and score is not None and n + 1 >= min_starts and score >= stop_score:
            break
    _, C_ba, p2p_ab, p2p_ba, info = best
    t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)
    if transport and (rezoom_start is None or max(len(s_a.mass), len(s_b.mass)) > max_targets):
        points_a, points_b = spectral_points(t(C_ba), t(shape_a.evecs), t(shape_b.evecs))
        p2p_ab, p2p_ba = (p.numpy() for p in sinkhorn_maps(points_a, points_b, t(shape_a.mass), t(shape_b.mass)))
    elif transport:
        out = zoomout_both(torch.as_tensor(p2p_ab), torch.as_tensor(p2p_ba), t(shape_a.evecs), t(shape_b.evecs),
                           t(shape_a.evecs_trans), t(shape_b.evecs_trans), min(rezoom_start, k_final), k_final,
                           step=rezoom_step, mass_a=t(shape_a.mass), mass_b=t(shape_b.mass), transport_every=True)
        p2p_ab, p2p_ba, C_ba = out[0].numpy(), out[1].numpy(), out[2].numpy().astype(np.float64)
        info.update(rezoom_start=int(min(rezoom_start, k_final)), rezoom_step=int(rezoom_step))
    info.update(starts=tried, starts_left=len(starts) - len(tried), k_final=k_final, zoomout_step=step,
                samples=int(len(sub_a)))
    return p2p_ab, p2p_ba, C_ba, info
