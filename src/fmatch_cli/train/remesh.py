"""Remeshing a triangle mesh: the same surface with another discretisation.

Each function takes vertices (n, 3) and faces (m, 3) and returns (vertices (n', 3), faces
(m', 3)) of a new mesh of the surface (`remade` also names the way it took): one connected,
edge-manifold piece, closed where the input is closed, wound as the input (each face's normal
on the same side, so a closed shape's signed volume keeps its sign), with no unreferenced vertex
and no zero-area face; a result that misses this raises InputError. subdivide and density keep
the input's vertices first and add the new ones after them, noise moves each in place, a
decimation's vertices are new. The random ones are deterministic given their numpy Generator.
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError

STRETCH = (2.0, 4.0)   # anisotropic: factors of the stretch along a random axis
SHARE = (0.3, 0.7)     # density: share of the faces on the denser side of the plane
NOISE_SD = (0.001, 0.003)  # remade: noise's standard deviation over sqrt(area)
WAYS = dict(  # remade: (vertices per vertex kept by the decimation, the share it keeps: least, most)
    decimate=(1.0, 0.1, 0.8), anisotropic=(1.0, 0.1, 0.8),
    subdivide=(4.0, 0.5, 1.0), density=(2.5, 0.5, 1.0), noise=(1.0, 0.5, 1.0))
MAX_TRIES = 20         # remade: draws before giving up


def decimate(v, f, ratio: float):
    """(v, f) with round(ratio * m) faces, by libigl's edge collapses (shortest edge first,
    merged at its midpoint); ratio in (0, 1)."""
    import igl

    v, f = _arrays(v, f)
    if not 0 < ratio < 1:
        raise InputError(f"a decimation keeps a share of the faces in (0, 1), not {ratio}")
    out_v, out_f = igl.decimate(np.asfortranarray(v), np.asfortranarray(f.astype(np.int32)),
                                max(4, int(round(ratio * len(f)))))[:2]
    return _checked(v, f, *_compact(np.ascontiguousarray(out_v), np.asarray(out_f, np.int64)), "decimation")


def subdivide(v, f):
    """(v, f) with every face split in four at its edges' midpoints (one level; the surface
    is unchanged, about 4x the vertices)."""
    v, f = _arrays(v, f)
    return _checked(v, f, *_split(v, f, np.ones(len(f), bool)), "subdivision")


def anisotropic(v, f, rng, ratio: float = 0.5, stretch=STRETCH):
    """(v, f) decimated to `ratio` of its faces while stretched along a random unit axis by a
    factor s drawn from `stretch`, then stretched back: its triangles are about s times shorter
    along that axis than across it."""
    v, f = _arrays(v, f)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    s = rng.uniform(*stretch)
    along = lambda x, by: x + (by - 1.0) * np.outer(x @ axis, axis)  # scale the axis component
    out_v, out_f = decimate(along(v, s), f, ratio)
    return _checked(v, f, along(out_v, 1.0 / s), out_f, "anisotropic decimation")


def density(v, f, rng, share=SHARE):
    """(v, f) with the faces on one side of a random plane split in four (red-green: a face
    with one split edge is halved, one with two gets its third too, so the mesh stays closed):
    that side, a share of the faces drawn from `share`, about 4x as dense as the other."""
    v, f = _arrays(v, f)
    normal = rng.normal(size=3)
    height = v[f].mean(axis=1) @ (normal / np.linalg.norm(normal))
    upper = height > np.quantile(height, 1.0 - rng.uniform(*share))
    return _checked(v, f, *_split(v, f, upper), "density split")


def noise(v, f, rng, sd: float = 0.003):
    """(v + Gaussian noise, f): each coordinate displaced with standard deviation sd x
    sqrt(surface area)."""
    from ..io.mesh import face_areas

    v, f = _arrays(v, f)
    scale = sd * np.sqrt(face_areas(v, f).sum())
    return _checked(v, f, v + rng.normal(0.0, scale, v.shape), f, "noise")


def remade(v, f, rng, targets=(3000, 20000)):
    """(v, f, way): one remeshing of the mesh, its vertex count roughly within `targets`.

    way, drawn uniformly among the WAYS that reach `targets` from the mesh's n vertices:
    'decimate' or 'anisotropic' (to a share of the faces), or a decimation (skipped above a
    share of 0.9) followed by 'subdivide' (4x the vertices), 'density' (about 2.5x) or 'noise'
    (sd drawn from NOISE_SD). The vertex count is drawn log-uniformly within what the way
    reaches inside `targets`, and sets the share. A result that fails its check is redrawn,
    up to MAX_TRIES times."""
    v, f = _arrays(v, f)
    n, lo, hi = len(v), float(targets[0]), float(targets[1])
    reach = {w: (max(lo, least * grows * n), min(hi, most * grows * n)) for w, (grows, least, most) in WAYS.items()}
    ways = [w for w, (a, b) in reach.items() if a <= b]
    if not ways:
        raise InputError(f"no remeshing of a {n}-vertex mesh has {lo:.0f}-{hi:.0f} vertices")
    for _ in range(MAX_TRIES):
        way = ways[int(rng.integers(len(ways)))]
        share = np.exp(rng.uniform(*np.log(reach[way]))) / (WAYS[way][0] * n)  # of the faces decimation keeps
        try:
            if way == "decimate":
                return (*decimate(v, f, share), way)
            if way == "anisotropic":
                return (*anisotropic(v, f, rng, share), way)
            base = decimate(v, f, share) if share < 0.9 else (v, f)
            if way == "subdivide":
                return (*subdivide(*base), way)
            if way == "density":
                return (*density(*base, rng), way)
            return (*noise(*base, rng, rng.uniform(*NOISE_SD)), way)
        except InputError:
            continue
    raise InputError(f"no remeshing of this mesh passed its check in {MAX_TRIES} tries")


def _arrays(v, f):
    from ..io.mesh import triangle_arrays

    return triangle_arrays(v, f, "remeshing needs a triangle mesh, not a point cloud")


def _split(v, f, marked_faces):
    """(v, f) with the faces marked (m,) bool split in four at their edges' midpoints and their
    neighbours halved or split so no edge is split on one side only (red-green refinement);
    each new face is wound as its parent. New vertices follow the old ones."""
    n = len(v)
    corner = np.sort(f[:, [[0, 1], [1, 2], [2, 0]]], axis=2)         # (m, 3, 2): edges ab, bc, ca
    key = corner[..., 0] * np.int64(n) + corner[..., 1]
    edges, eid = np.unique(key, return_inverse=True)
    eid = eid.reshape(-1, 3)
    split = np.zeros(len(edges), bool)
    split[eid[marked_faces]] = True
    while True:  # closure: a face with two split edges has its third split too
        two = split[eid].sum(axis=1) == 2
        if not two.any():
            break
        split[eid[two]] = True
    mid = np.full(len(edges), -1, np.int64)
    mid[split] = n + np.arange(split.sum())
    ends = np.stack([edges[split] // n, edges[split] % n], axis=1)
    v = np.vstack([v, v[ends].mean(axis=1)])
    a, b, c = f.T
    m0, m1, m2 = mid[eid].T
    k = split[eid]
    count = k.sum(axis=1)
    red = count == 3
    out = [f[count == 0], np.c_[a, m0, m2][red], np.c_[m0, b, m1][red], np.c_[m2, m1, c][red], np.c_[m0, m1, m2][red]]
    for j, halves in ((0, ((a, m0, c), (m0, b, c))), (1, ((a, b, m1), (a, m1, c))), (2, ((a, b, m2), (m2, b, c)))):
        green = (count == 1) & k[:, j]
        out += [np.stack(t, axis=1)[green] for t in halves]
    return v, np.vstack(out)


def _compact(v, f):
    """(v, f) without unreferenced vertices, the others in their order."""
    used = np.unique(f)
    if len(used) == len(v):
        return v, f
    new = np.full(len(v), -1, np.int64)
    new[used] = np.arange(len(used))
    return v[used], new[f]


def _checked(v0, f0, v, f, what):
    """(v, f) when it is one connected edge-manifold piece, wound consistently and as the input
    (v0, f0), closed where that is closed, with no zero-area face and no unreferenced vertex;
    else InputError."""
    from ..io.mesh import components, face_areas, unique_edges
    from ..geometry.orientation import enclosed_volume

    v, f = np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)
    n = len(v)
    directed = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    edges, counts = unique_edges(f, n)
    closed = not (unique_edges(f0, len(v0))[1] == 1).any()
    scale = max(float(np.ptp(v, axis=0).max()), 1e-300)
    checks = (  # (fails, what is wrong), in order: each later one assumes the earlier ones pass
        (lambda: len(np.unique(f)) != n, "has unreferenced vertices"),
        (lambda: (counts > 2).any(), "has non-manifold edges"),
        (lambda: len(np.unique(directed[:, 0] * np.int64(n) + directed[:, 1])) < len(directed),
         "is wound inconsistently"),  # a directed edge twice: two faces disagree across it
        (lambda: closed and (counts == 1).any(), "opened the closed surface"),
        (lambda: (face_areas(v, f) <= 1e-14 * scale * scale).any(), "has zero-area faces"),
        (lambda: components(n, edges)[0] > 1, "fell apart"),
        (lambda: closed and enclosed_volume(v, f) * enclosed_volume(v0, f0) <= 0, "turned the faces inside out"),
    )
    for fails, problem in checks:
        if fails():
            raise InputError(f"the {what} {problem}")
    return v, f
