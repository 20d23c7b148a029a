"""coverage.coverage_mask: the region of B that a partial A covers."""
import numpy as np
import pytest

from fmatch_cli.matching.coverage import coverage_mask, coverage_summary, region_iou, vertex_areas


@pytest.fixture(scope="module")
def human():
    from fmatch_cli.io.mesh import load_mesh
    import os

    here = os.path.dirname(os.path.abspath(__file__))
    m = load_mesh(os.path.join(here, "..", "examples", "meshes", "human_rest_3k.obj"))
    return m.vertices, m.faces


def _upper_part(verts):
    """True region: the vertices above the median height (y up in the example meshes)."""
    return verts[:, 1] > np.median(verts[:, 1])


def test_coarse_hits_close_into_the_region(human):
    verts, faces = human
    region = _upper_part(verts)
    rng = np.random.default_rng(0)
    # a coarse partial A: half the region's vertices, each matched to itself
    p2p_ab = rng.choice(np.flatnonzero(region), size=region.sum() // 2, replace=False)
    areas = vertex_areas(verts, faces)
    hits = np.zeros(len(verts), bool)
    hits[p2p_ab] = True
    mask = coverage_mask(p2p_ab, verts, faces)
    assert region_iou(hits, region, areas) < 0.6          # the bare support leaves gaps
    assert region_iou(mask, region, areas) > 0.9
    assert mask[p2p_ab].mean() > 0.98   # all but pieces under 5% of the area (a hand below the cut)


def test_stray_matches_are_dropped(human):
    verts, faces = human
    region = _upper_part(verts)
    rng = np.random.default_rng(1)
    inside = np.flatnonzero(region)
    far = verts[:, 1] < np.quantile(verts[:, 1], 0.3)
    stray = rng.choice(np.flatnonzero(far), size=8, replace=False)   # isolated wrong matches
    p2p_ab = np.concatenate([inside, stray])
    mask = coverage_mask(p2p_ab, verts, faces)
    kept_stray = mask[stray].sum()
    assert kept_stray == 0
    assert coverage_mask(p2p_ab, verts, faces, min_piece=0)[stray].all()  # without the filter they stay
    summary = coverage_summary(mask, verts, faces)
    assert summary["vertices"] == mask.sum()
    assert 0.35 < summary["area_fraction"] < 0.65


def test_collapsed_map_grows_to_the_area_share(human):
    verts, faces = human
    region = _upper_part(verts)
    areas = vertex_areas(verts, faces)
    share = areas[region].sum() / areas.sum()
    # a map that piles A onto a small patch in the middle of the region
    centre = verts[region].mean(axis=0)
    patch = np.argsort(np.linalg.norm(verts - centre, axis=1))[:60]
    p2p_ab = np.repeat(patch, 20)
    core = coverage_mask(p2p_ab, verts, faces)
    grown = coverage_mask(p2p_ab, verts, faces, area_fraction=share)
    assert region_iou(core, region, areas) < 0.2
    assert region_iou(grown, region, areas) > 0.6
    assert abs(areas[grown].sum() / areas.sum() - share) < 0.02
    assert grown[patch].all()


def test_full_support_covers_everything(human):
    verts, faces = human
    assert coverage_mask(np.arange(len(verts)), verts, faces).all()


def test_point_cloud_target():
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(500, 3))
    half = pts[:, 0] > 0
    mask = coverage_mask(np.flatnonzero(half), pts, np.zeros((0, 3), int))
    assert mask[half].all() and mask.sum() < 0.8 * len(pts)
