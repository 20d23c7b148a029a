"""fmatch view: the page's data (unit tests), the commands, and the page itself in headless Chromium.

The browser tests need Debian's `chromium` (`.ci/run` installs it where it can) and skip with
a message where it is absent; set FMATCH_CHROMIUM to use another Chromium binary.
"""
from __future__ import annotations

import base64
import html
import json
import os
import re
import shutil
import subprocess

import numpy as np
import pytest

from conftest import EXAMPLES, icosphere, run_cli, write_mesh

REST = os.path.join(EXAMPLES, "human_rest_3k.obj")
FIGHT = os.path.join(EXAMPLES, "human_fight01_3k.obj")
RUN = os.path.join(EXAMPLES, "human_run01_3k.obj")

CHROMIUM_FLAGS = ["--headless=new", "--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader",
                  "--disable-gpu-sandbox", "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--hide-scrollbars"]
WINDOW = (1000, 520)


def embedded(page_path) -> dict:
    """The JSON a page embeds (#fmatch-data)."""
    text = open(page_path, encoding="utf-8").read()
    m = re.search(r'<script type="application/json" id="fmatch-data">(.*?)</script>', text, re.S)
    return json.loads(m.group(1))


def b64(s, dtype):
    return np.frombuffer(base64.b64decode(s), dtype=dtype)


def nearest_map(src, dst):
    """A cheap, deterministic, imperfect map src -> dst: nearest vertex in space."""
    from scipy.spatial import cKDTree

    from fmatch_cli.io.mesh import load_mesh
    from fmatch_cli.outputs.transfer import original_arrays

    va, vb = original_arrays(load_mesh(src))[0], original_arrays(load_mesh(dst))[0]
    return cKDTree(vb).query(va)[1]


# ----------------------------------------------------------------------------- page data


def test_display_mesh_is_the_mesh_below_the_limit_and_decimated_above_it():
    from fmatch_cli.outputs.view import display_mesh

    v, f = icosphere(5)                                      # 10242 vertices
    same = display_mesh(v, f, limit=len(v))
    assert not same.decimated and len(same.verts) == len(v)
    np.testing.assert_array_equal(same.faces, f)
    dm = display_mesh(v, f, limit=2000)
    assert dm.decimated and 1000 < len(dm.verts) <= 2400 and len(dm.faces) > 0
    assert dm.faces.max() < len(dm.verts)
    # each display vertex stands for a distinct original vertex close to it
    assert len(np.unique(dm.orig)) == len(dm.orig) and dm.orig.max() < len(v)
    edge = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1).mean()
    assert np.linalg.norm(dm.verts - v[dm.orig], axis=1).max() < 8 * edge
    near = dm.nearest_display(v)
    assert near.shape == (len(v),) and np.linalg.norm(dm.verts[near] - v, axis=1).max() < 8 * edge


def test_non_manifold_mesh_is_clustered_for_display():
    from fmatch_cli.outputs.view import display_mesh

    v, f = icosphere(4)
    f = np.concatenate([f, f[:50][:, [0, 2, 1]]])            # edges with four faces
    dm = display_mesh(v, f, limit=500)
    assert dm.decimated and len(dm.verts) <= 500 and len(dm.faces) > 0
    assert dm.faces.max() < len(dm.verts) and dm.orig.max() < len(v)


def test_page_of_a_5k_pair_stays_under_2_mb():
    import trimesh

    from fmatch_cli.outputs.view import page_data, render_html

    s = trimesh.creation.uv_sphere(count=[52, 50])
    v, f = np.asarray(s.vertices), np.asarray(s.faces)
    assert len(v) >= 5000
    p2p = np.random.default_rng(0).integers(0, len(v), len(v))
    errors = np.random.default_rng(1).random(len(v)) * 0.1
    page = render_html(page_data(v, f, v, f, p2p, p2p, errors=errors, gt_a=np.arange(len(v))))
    assert len(page.encode()) < 2_000_000


def test_vertex_errors_average_each_vertex_pairs_and_leave_the_others_empty():
    from fmatch_cli.outputs.view import fill_nearest, heat_colors, vertex_errors

    e = vertex_errors([0.1, 0.3, 0.05], [2, 2, 0], 4)
    np.testing.assert_allclose(e[[0, 2]], [0.05, 0.2])
    assert np.isnan(e[[1, 3]]).all()
    rgb = heat_colors(e)
    assert rgb.dtype == np.uint8 and (rgb[1] == rgb[3]).all() and not (rgb[0] == rgb[2]).all()
    filled = fill_nearest(e, np.array([[0.0, 0, 0], [0.1, 0, 0], [1, 0, 0], [0.9, 0, 0]]))
    np.testing.assert_allclose(filled, [0.05, 0.05, 0.2, 0.2])


def test_index_lists_pairs_worst_first_with_failures_last():
    from fmatch_cli.evaluate import PairResult
    from fmatch_cli.outputs.view import index_html

    rows = [(PairResult("a", "b", errors=np.array([0.01, 0.03])), "a__b.html"),
            (PairResult("c", "d", error="no prediction"), None),
            (PairResult("e", "f", errors=np.array([0.2])), "e__f.html")]
    text = index_html(rows)
    assert text.index("e__f.html") < text.index("a__b.html") < text.index("no prediction")
    assert "2 of 3 pairs evaluated" in text


def test_page_embeds_the_map_the_colours_of_transfer_and_the_mean_of_eval(tmp_path):
    from fmatch_cli.outputs.transfer import original_arrays, reference_colors
    from fmatch_cli.io.mesh import load_mesh

    p2p = nearest_map(REST, RUN)
    np.savetxt(tmp_path / "m.txt", p2p, fmt="%d")
    page = tmp_path / "p.html"
    code, out, err = run_cli("view", REST, RUN, tmp_path / "m.txt", "-o", page, "--gt", "identity")
    assert code == 0, err
    d = embedded(page)
    np.testing.assert_array_equal(b64(d["a"]["map"]["target"], "<i4"), p2p)
    rgb_b = reference_colors(original_arrays(load_mesh(RUN))[0])
    np.testing.assert_array_equal(b64(d["b"]["rgb"], "u1").reshape(-1, 3), rgb_b)
    np.testing.assert_array_equal(b64(d["a"]["rgb"], "u1").reshape(-1, 3), rgb_b[p2p])
    code, out, err = run_cli("eval", REST, RUN, tmp_path / "m.txt", "--gt", "identity", "--json")
    assert code == 0, err
    mean = json.loads(out)["summary"]["mean_error_x100"]
    assert 100 * b64(d["errors"]["values"], "<f8").mean() == pytest.approx(mean, rel=1e-12)
    assert "b" not in d or "map" not in d["b"]


def test_view_bad_input_is_one_line(tmp_path):
    np.savetxt(tmp_path / "short.txt", np.arange(10), fmt="%d")
    code, out, err = run_cli("view", REST, RUN, tmp_path / "short.txt", "-o", tmp_path / "p.html")
    assert code == 3 and err.count("\n") == 1 and "map has 10 entries" in err
    assert not (tmp_path / "p.html").exists()
    code, out, err = run_cli("view", REST, RUN, tmp_path / "short.txt", "-o", tmp_path / "p.txt")
    assert code == 2 and ".html" in err
    code, out, err = run_cli("view", REST, RUN, tmp_path / "short.txt", "-o", tmp_path / "p.html",
                             "--gt", "identity", "--gt-a", tmp_path / "x.vts")
    assert code == 2 and "excludes" in err


def test_eval_view_dir_writes_a_page_per_pair_and_an_index_by_error(tmp_path):
    from fmatch_cli.io.mesh import load_mesh
    from fmatch_cli.outputs.transfer import original_arrays

    data, pred = tmp_path / "data", tmp_path / "pred"
    for sub in ("off", "corres"):
        (data / sub).mkdir(parents=True)
    pred.mkdir()
    names = []
    for path in (REST, RUN, FIGHT):
        name = os.path.splitext(os.path.basename(path))[0]
        names.append(name)
        v, f = original_arrays(load_mesh(path))
        write_mesh(data / "off" / f"{name}.off", v, f)
        np.savetxt(data / "corres" / f"{name}.vts", np.arange(1, len(v) + 1), fmt="%d")
    rest, run, fight = names
    np.savetxt(pred / f"{rest}__{run}.txt", nearest_map(REST, RUN), fmt="%d")        # poor
    np.savetxt(pred / f"{rest}__{fight}.txt", np.arange(3012), fmt="%d")              # exact
    (tmp_path / "pairs.txt").write_text(f"{rest} {fight}\n{rest} {run}\n{run} {fight}\n")
    pages = tmp_path / "pages"
    code, out, err = run_cli("eval", "--data", data, "--pairs", tmp_path / "pairs.txt", "--pred-dir", pred,
                             "--view-dir", pages, "--json", "-q")
    assert code == 5, err                                  # the third pair has no prediction
    means = {(p["a"], p["b"]): p.get("mean_error_x100") for p in json.loads(out)["pairs"]}
    index = (pages / "index.html").read_text()
    links = re.findall(r'href="([^"]+\.html)"', index)
    assert links == [f"{rest}__{run}.html", f"{rest}__{fight}.html"]  # worst first
    assert f"{run} \u2192 {fight}" in index and "no prediction" in index
    for a, b in ((rest, run), (rest, fight)):
        d = embedded(pages / f"{a}__{b}.html")
        assert 100 * b64(d["errors"]["values"], "<f8").mean() == pytest.approx(means[(a, b)], rel=1e-12)
        assert d["index_href"] == "index.html"
    assert (pages / "fmatch-three-0.170.0.js").stat().st_size > 500_000   # shared by the pages
    assert (pages / f"{rest}__{run}.html").stat().st_size < 400_000


def test_match_view_writes_the_page_of_the_computed_maps(tmp_path):
    from test_train import small_cfg, write_spheres

    from fmatch_cli.train.trainer import Trainer

    files = write_spheres(str(tmp_path))
    model = str(tmp_path / "tiny.pt")
    Trainer(files, small_cfg(1), model, cache_dir=str(tmp_path / "c"), log=lambda *a: None).run()
    page = tmp_path / "m.html"
    code, out, err = run_cli("match", files[0], files[1], "-o", tmp_path / "m.txt", "--view", page,
                             "--model", model, "--tta", 0, "--cache-dir", tmp_path / "c", "-q")
    assert code == 0, err
    d = embedded(page)
    np.testing.assert_array_equal(b64(d["a"]["map"]["target"], "<i4"), np.loadtxt(tmp_path / "m.txt", dtype=int))
    assert "map" in d["b"]                                 # B -> A from the both-ways refinement
    assert not (tmp_path / "m_ba.txt").exists()            # written only with --both


# ----------------------------------------------------------------------------- in the browser


@pytest.fixture(scope="module")
def chromium():
    exe = os.environ.get("FMATCH_CHROMIUM") or next(
        (p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)
    if not exe:
        pytest.skip("headless Chromium not found (Debian: apt-get install chromium; .ci/run installs it), "
                    "so the page cannot be opened in a browser")
    return exe


def browse(exe, tmp_path, url, *args):
    cmd = [exe, *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile'}", f"--window-size={WINDOW[0]},{WINDOW[1]}",
           "--virtual-time-budget=8000", *args, url]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


def page_state(exe, tmp_path, page, hash_="selftest"):
    dom = browse(exe, tmp_path, f"file://{page}#{hash_}", "--dump-dom")
    m = re.search(r'<pre id="fmatch-state"[^>]*>(.*?)</pre>', dom, re.S)
    assert m, dom[-2000:]
    state = json.loads(html.unescape(m.group(1)))
    assert "error" not in state, state["error"]
    return state


@pytest.fixture(scope="module")
def pair_page(tmp_path_factory):
    """REST -> FIGHT with nearest-point maps both ways and ground truth on every third vertex."""
    tmp = tmp_path_factory.mktemp("view")
    p2p_ab, p2p_ba = nearest_map(REST, FIGHT), nearest_map(FIGHT, REST)
    np.savetxt(tmp / "ab.txt", p2p_ab, fmt="%d")
    np.savetxt(tmp / "ba.txt", p2p_ba, fmt="%d")
    gt = np.arange(0, 3012, 3)
    np.savetxt(tmp / "gt.txt", gt, fmt="%d")
    page = tmp / "pair.html"
    code, out, err = run_cli("view", REST, FIGHT, tmp / "ab.txt", "--map-ba", tmp / "ba.txt", "-o", page,
                             "--gt-a", tmp / "gt.txt", "--gt-b", tmp / "gt.txt")
    assert code == 0, err
    code, out, err = run_cli("eval", REST, FIGHT, tmp / "ab.txt", "--gt-a", tmp / "gt.txt", "--gt-b", tmp / "gt.txt",
                             "--json")
    assert code == 0, err
    return dict(page=page, p2p_ab=p2p_ab, p2p_ba=p2p_ba, mean=json.loads(out)["summary"]["mean_error_x100"])


def test_browser_click_marks_the_mapped_vertex_and_the_mean_is_evals(chromium, tmp_path, pair_page):
    state = page_state(chromium, tmp_path, pair_page["page"])
    assert state["ready"]
    t = state["selftest"]
    a = t["click_a"]
    assert a["side"] == "a" and a["vertex_a"] == t["target_a"]           # the clicked vertex is picked
    assert a["vertex_b"] == pair_page["p2p_ab"][a["vertex_a"]]             # its match, as the map says
    b = t["click_b"]
    assert b["vertex_b"] == t["target_b"] and b["vertex_a"] == pair_page["p2p_ba"][b["vertex_b"]]
    assert state["n_errors"] == 1004
    assert state["mean_error_x100"] == pytest.approx(pair_page["mean"], rel=1e-12, abs=0)
    code, out, err = run_cli("eval", REST, FIGHT, pair_page["page"].parent / "ab.txt",
                             "--gt-a", pair_page["page"].parent / "gt.txt", "--gt-b", pair_page["page"].parent / "gt.txt")
    assert f"{state['mean_error_x100']:.2f}" in out                        # the number eval prints


def test_browser_screenshot_shows_both_shapes(chromium, tmp_path, pair_page):
    import matplotlib.image as mpimg

    shot = tmp_path / "shot.png"
    browse(chromium, tmp_path, f"file://{pair_page['page']}#mode=error", f"--screenshot={shot}")
    img = (mpimg.imread(shot)[..., :3] * 255).round()
    h, w = img.shape[:2]
    assert (w, h) == WINDOW
    stage = img[int(0.2 * h):int(0.95 * h)]                                 # below the header and labels
    background = stage[-5, 5]
    drawn = np.abs(stage - background).max(axis=2) > 24
    half = w // 2
    left, right = drawn[:, 20:half - 20].mean(), drawn[:, half + 20:w - 60].mean()   # not the divider or bar
    assert 0.03 < left < 0.6 and 0.03 < right < 0.6, (left, right)


def test_browser_decimated_page_reports_original_vertices(chromium, tmp_path):
    v, f = icosphere(5)
    write_mesh(tmp_path / "s.off", v, f)
    p2p = np.random.default_rng(0).permutation(len(v))
    np.savetxt(tmp_path / "m.txt", p2p, fmt="%d")
    page = tmp_path / "s.html"
    code, out, err = run_cli("view", tmp_path / "s.off", tmp_path / "s.off", tmp_path / "m.txt", "-o", page,
                             "--max-vertices", 2000)
    assert code == 0, err
    state = page_state(chromium, tmp_path, page)
    a = state["selftest"]["click_a"]
    assert a["vertex_a"] == state["selftest"]["target_a"] and a["vertex_b"] == p2p[a["vertex_a"]]
    assert a["display_a"] < 2400 and "click_b" not in state["selftest"]     # no map B -> A given
