"""Evaluation: geodesic errors against independent computations, PCK/AUC, the eval command."""
import json
import os

import numpy as np
import pytest

from conftest import coloured, png_pixels
from fmatch_cli import evaluate as ev
from fmatch_cli.cli import main
from fmatch_cli.io.map_files import pair_output_name, write_map
from fmatch_cli.io.mesh import load_mesh

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MESHES = os.path.join(REPO, "examples", "meshes")


def grid(nx, ny, h=1.0):
    """Flat grid, every quad split along its (i, j)-(i+1, j+1) diagonal; vertex (i, j) = i * ny + j."""
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    verts = np.c_[i.ravel() * h, j.ravel() * h, np.zeros(nx * ny)]
    faces = []
    for a in range(nx - 1):
        for b in range(ny - 1):
            v00, v10, v11, v01 = a * ny + b, (a + 1) * ny + b, (a + 1) * ny + b + 1, a * ny + b + 1
            faces += [(v00, v10, v11), (v00, v11, v01)]
    return verts, np.array(faces)


def grid_edge_distance(p, q, ny, h):
    """Shortest path along the grid's edges (axis steps h, diagonal steps h*sqrt(2) along +,+)."""
    da, db = q // ny - p // ny, q % ny - p % ny
    if da * db > 0:
        m = min(abs(da), abs(db))
        return h * (np.sqrt(2) * m + abs(abs(da) - abs(db)))
    return h * (abs(da) + abs(db))


def run(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    out = capsys.readouterr()
    return e.value.code, out.out, out.err


# ----------------------------------------------------------------------------- library


def test_dijkstra_errors_match_grid_formula():
    nx, ny, h = 9, 7, 0.5
    v, f = grid(nx, ny, h)
    n = len(v)
    rng = np.random.default_rng(0)
    gt_a = rng.choice(n, 30, replace=False)
    gt_b = rng.integers(0, n, 30)
    p2p = rng.integers(0, n, n)
    err = ev.geodesic_errors(v, f, p2p, gt_a, gt_b)
    area = (nx - 1) * (ny - 1) * h * h
    want = [grid_edge_distance(p2p[a], b, ny, h) / np.sqrt(area) for a, b in zip(gt_a, gt_b)]
    np.testing.assert_allclose(err, want, rtol=1e-6)


def test_exact_geodesic_on_plane_is_euclidean():
    v, f = grid(6, 5, 0.3)
    rng = np.random.default_rng(1)
    gt_a = np.arange(len(v))
    gt_b = rng.integers(0, len(v), len(v))
    p2p = rng.integers(0, len(v), len(v))
    err = ev.geodesic_errors(v, f, p2p, gt_a, gt_b, method="exact")
    want = np.linalg.norm(v[p2p[gt_a]] - v[gt_b], axis=1) / np.sqrt(5 * 4 * 0.09)
    np.testing.assert_allclose(err, want, rtol=1e-5, atol=1e-7)


def test_identity_gives_zero_and_auc_one():
    v, f = grid(5, 5)
    n = len(v)
    err = ev.geodesic_errors(v, f, np.arange(n), np.arange(n), np.arange(n))
    assert np.all(err == 0)
    assert ev.auc(err) == pytest.approx(1.0)
    thr, pck = ev.pck_curve(err)
    assert len(thr) == 40 and thr[0] == 0 and thr[-1] == pytest.approx(0.1)
    assert np.all(pck == 1)


def test_pck_and_auc():
    errors = np.array([0.0, 0.05, 0.2, 0.2])
    thr, pck = ev.pck_curve(errors, [0.0, 0.05, 0.1])
    assert pck.tolist() == [0.25, 0.5, 0.5]
    assert ev.auc(thr, pck) == pytest.approx((0.375 * 0.05 + 0.5 * 0.05) / 0.1)
    assert ev.auc(np.full(10, 0.5)) == 0.0
    assert ev.auc(errors, thresholds=[0.0, 0.05, 0.1]) == ev.auc(thr, pck)


def test_chunked_and_swapped_paths_agree(monkeypatch):
    v, f = grid(8, 8)
    rng = np.random.default_rng(2)
    src, tgt = rng.integers(0, 64, 200), rng.integers(0, 64, 200)
    full = ev.GeodesicDistances(v, f).from_sources(np.arange(64))
    want = full[src, tgt]
    monkeypatch.setattr(ev, "_CHUNK_BYTES", 8 * 64 * 3)   # 3 rows per chunk
    chunked = ev.GeodesicDistances(v, f, keep_bytes=0)
    np.testing.assert_allclose(chunked.between(src, tgt), want, rtol=1e-6)
    assert len(chunked._src) == 0                       # nothing kept
    few = ev.GeodesicDistances(v, f)
    np.testing.assert_allclose(few.between(src, np.full(200, 5)), full[src, 5], rtol=1e-6)
    assert few._src.tolist() == [5]                     # one row from the side with fewer vertices


def test_unreachable_pairs_get_finite_error():
    v1, f1 = grid(3, 3)
    v = np.vstack([v1, v1 + [10, 0, 0]])
    f = np.vstack([f1, f1 + 9])
    with pytest.warns(UserWarning, match="connected pieces"):
        err = ev.geodesic_errors(v, f, np.arange(18), [0, 1], [0, 12])
    assert err[0] == 0 and np.isfinite(err[1]) and err[1] > 0


def test_geodesic_disk_cache(tmp_path, monkeypatch):
    v, f = grid(4, 4)
    g = ev.GeodesicDistances(v, f, method="exact", cache_dir=str(tmp_path))
    rows = g.from_sources([3, 0, 3])
    assert rows.shape == (3, 16) and np.array_equal(rows[0], rows[2])
    again = ev.GeodesicDistances(v, f, method="exact", cache_dir=str(tmp_path))
    monkeypatch.setattr(again, "_compute", lambda src: pytest.fail("recomputed a cached row"))
    np.testing.assert_array_equal(again.from_sources([0, 3]), rows[[1, 0]])
    files = os.listdir(tmp_path / "geodesic")
    assert len(files) == 1 and files[0].endswith(".npz")
    (tmp_path / "geodesic" / files[0]).write_bytes(b"garbage")
    with pytest.warns(UserWarning, match="corrupt"):
        third = ev.GeodesicDistances(v, f, method="exact", cache_dir=str(tmp_path))
        np.testing.assert_allclose(third.from_sources([3]), rows[:1])


def test_baryc_ground_truth_on_partial_shape(tmp_path):
    v, f = grid(4, 4)
    full = tmp_path / "full.off"
    full.write_text("OFF\n16 18 0\n" + "".join(f"{x} {y} {z}\n" for x, y, z in v)
                    + "".join(f"3 {a} {b} {c}\n" for a, b, c in f))
    keep = np.arange(8)                            # the partial shape: first two rows of the grid
    pf = f[np.all(f < 8, axis=1)]
    part = tmp_path / "part.off"
    part.write_text(f"OFF\n8 {len(pf)} 0\n" + "".join(f"{x} {y} {z}\n" for x, y, z in v[keep])
                    + "".join(f"3 {a} {b} {c}\n" for a, b, c in pf))
    lines = []
    for i in keep:                                 # any face containing i, heaviest weight on i
        fi = int(np.flatnonzero((f == i).any(axis=1))[0])
        w = np.where(f[fi] == i, 0.8, 0.1)
        lines.append(f"{fi + 1} {w[0]} {w[1]} {w[2]}")
    gt = tmp_path / "part.baryc_gt"
    gt.write_text("\n".join(lines) + "\n")
    ga, gb = ev.load_ground_truth(load_mesh(str(part)), load_mesh(str(full)), str(gt))
    assert ga.tolist() == list(range(8)) and gb.tolist() == list(range(8))


# ----------------------------------------------------------------------------- the eval command


@pytest.fixture(scope="module")
def humans():
    return [os.path.join(MESHES, f"human_{p}_3k.obj") for p in ("rest", "run01", "fight01")]


def perturbed_identity(n, k=300, seed=0):
    rng = np.random.default_rng(seed)
    p2p = np.arange(n)
    idx = rng.choice(n, k, replace=False)
    p2p[idx] = rng.integers(0, n, k)
    return p2p


def test_eval_identity_gt_cli(tmp_path, humans, capsys):
    a, b = humans[0], humans[1]
    mb = load_mesh(b)
    p2p = perturbed_identity(mb.n_original)
    corr = str(tmp_path / "map.txt")
    write_map(corr, p2p)
    plot = str(tmp_path / "pck.png")
    code, out, err = run(["eval", a, b, corr, "--gt", "identity", "--json", "--plot", plot, "-q"], capsys)
    assert code == 0, err
    res = json.loads(out)
    want = ev.geodesic_errors(mb.vertices, mb.faces, mb.to_cleaned[p2p], np.arange(mb.n_original),
                              mb.to_cleaned[np.arange(mb.n_original)])
    assert res["summary"]["mean_error_x100"] == pytest.approx(100 * want.mean(), rel=1e-6)
    assert 0 < res["summary"]["auc"] < 1
    assert res["pairs"][0]["n_gt"] == mb.n_original
    px = png_pixels(plot)
    curve = np.argwhere(coloured(px))  # the PCK curve is the plot's one coloured line
    assert len(curve) > 200, len(curve)
    # most vertices are exact, so the curve runs near PCK 1: in the upper half of the image
    assert np.median(curve[:, 0]) < 0.5 * px.shape[0]
    # identity map: zero error, AUC 1; vertex lists as 1-based .vts give the same as identity
    write_map(corr, np.arange(mb.n_original))
    code, out, err = run(["eval", a, b, corr, "--gt", "identity", "--json"], capsys)
    assert code == 0 and json.loads(out)["summary"]["auc"] == 1.0
    vts = tmp_path / "id.vts"
    vts.write_text("".join(f"{i + 1}\n" for i in range(mb.n_original)))
    write_map(corr, p2p)
    code, out, _ = run(["eval", a, b, corr, "--gt-a", str(vts), "--gt-b", str(vts), "--json"], capsys)
    assert json.loads(out)["summary"]["mean_error_x100"] == pytest.approx(100 * want.mean(), rel=1e-6)
    code, out, _ = run(["eval", a, b, corr, "--gt", "identity"], capsys)   # the table
    assert code == 0 and "mean error" in out


def test_eval_bad_inputs_cli(tmp_path, humans, capsys):
    a, b = humans[0], humans[1]
    corr = tmp_path / "short.txt"
    corr.write_text("0\n1\n")
    code, _, err = run(["eval", a, b, str(corr), "--gt", "identity"], capsys)
    assert code == 3 and err.count("\n") == 1 and "2 entries" in err
    code, _, err = run(["eval", a, b, str(corr)], capsys)
    assert code == 2 and "ground truth" in err
    code, _, err = run(["eval", a, b, str(corr), "--gt-a", "x.vts"], capsys)
    assert code == 2 and "--gt-b" in err
    code, _, err = run(["eval", "--data", str(tmp_path)], capsys)
    assert code == 2


def _write_off(path, mesh):
    v, f = mesh.vertices, mesh.faces
    with open(path, "w") as fh:
        fh.write(f"OFF\n{len(v)} {len(f)} 0\n")
        np.savetxt(fh, v, fmt="%.9g")
        np.savetxt(fh, np.c_[np.full(len(f), 3), f], fmt="%d")


def test_eval_dataset_mode(tmp_path, humans, capsys):
    data, pred = tmp_path / "data", tmp_path / "pred"
    for sub in ("off", "corres"):
        (data / sub).mkdir(parents=True)
    pred.mkdir()
    names = ["rest", "run", "fight"]
    n = None
    for name, path in zip(names, humans):
        m = load_mesh(path)
        n = m.n_original
        _write_off(data / "off" / f"{name}.off", m)
        (data / "corres" / f"{name}.vts").write_text("".join(f"{i + 1}\n" for i in range(0, n, 3)))
    pairs = [("rest", "run"), ("run", "rest"), ("fight", "run"), ("rest", "fight")]
    (tmp_path / "pairs.txt").write_text("".join(f"{a} {b}\n" for a, b in pairs))
    maps = {p: perturbed_identity(n, seed=i) for i, p in enumerate(pairs[:3])}
    write_map(str(pred / pair_output_name("rest", "run")), maps[pairs[0]])
    write_map(str(pred / pair_output_name("run", "rest", ".npy")), maps[pairs[1]])
    write_map(str(pred / pair_output_name("fight", "run")), maps[pairs[2]])
    csv = tmp_path / "res.csv"
    argv = ["eval", "--data", str(data), "--pairs", str(tmp_path / "pairs.txt"), "--pred-dir", str(pred),
            "--csv", str(csv), "--json", "-q"]
    code, out, err = run(argv, capsys)
    assert code == 5                                    # one prediction missing
    assert "rest -> fight" in err and "rest__fight.txt" in err
    res = json.loads(out)
    assert res["summary"]["n_evaluated"] == 3 and res["summary"]["n_failed"] == 1
    rows = csv.read_text().splitlines()
    assert len(rows) == 5 and rows[0].startswith("a,b,")
    mb = load_mesh(humans[1])
    gt = np.arange(0, n, 3)
    want = ev.geodesic_errors(mb.vertices, mb.faces, maps[pairs[0]], gt, gt)
    assert res["pairs"][0]["mean_error_x100"] == pytest.approx(100 * want.mean(), rel=1e-5)
    assert res["summary"]["mean_error_x100"] == pytest.approx(
        np.mean([p["mean_error_x100"] for p in res["pairs"][:3]]))


@pytest.mark.data
def test_faust_pair_ground_truth_map(fmatch_data):
    root = os.path.join(fmatch_data, "FAUST_r")
    if not os.path.isdir(os.path.join(root, "off")):
        pytest.skip(f"FAUST_r not found in {fmatch_data} (set FMATCH_DATA)")
    from fmatch_cli.io.map_files import read_vertex_list

    a, b = "tr_reg_080", "tr_reg_081"
    ma, mb = load_mesh(f"{root}/off/{a}.off"), load_mesh(f"{root}/off/{b}.off")
    ga = read_vertex_list(f"{root}/corres/{a}.vts", ma.n_original)
    gb = read_vertex_list(f"{root}/corres/{b}.vts", mb.n_original)
    geo = ev.mesh_geodesics(mb)
    p2p = np.random.default_rng(0).integers(0, mb.n_original, ma.n_original)
    bad = ev.evaluate_pair(ma, mb, p2p, ga, gb, geo=geo)
    p2p[ga] = gb                        # the ground truth itself (a vertex hit twice keeps one match)
    good = ev.evaluate_pair(ma, mb, p2p, ga, gb, geo=geo)
    assert good.summary()["mean_error_x100"] < bad.summary()["mean_error_x100"] / 20
    assert good.summary()["auc"] > 0.9 > 0.2 > bad.summary()["auc"]
