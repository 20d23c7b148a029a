"""Can the Laplacian spectrum (unit area) tell people from animals on shapes no model saw?

    FMATCH_DATA=... python experiments/spectral_choice.py [--k 40] [--out experiments/results/spectral_choice.json]

Reference shapes: the FAUST_r training shapes (people) and the SMAL_r training shapes (animals).
Every other shape is classed by its nearest reference signature (log of the first k non-zero
eigenvalues over their index, Weyl's law) for several k: the training shapes themselves with
their own subject or the nearest other shape left out (leave one subject / shape out), and
remade copies of them (decimated to a third and a half, midpoint-subdivided, anisotropically
stretched and remeshed, non-uniformly dense, noisy, turned and rescaled), the SHREC'16 full
shapes (TOSCA) and the CC0 MakeHuman bodies. Prints each group's count routed right.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "src"))


def evals_of(v, f, k):
    from fmatch_cli.io.mesh import validate
    from fmatch_cli.spectral.basis import eigenbasis, laplacian, normalise

    mesh = validate("shape", np.asarray(v, float), np.asarray(f))
    W, mass0 = laplacian(mesh.vertices, mesh.faces, mesh.needs_robust_laplacian)
    _, _, scale = normalise(mesh.vertices, mesh.faces, mesh.needs_robust_laplacian, mass=mass0)
    return eigenbasis(W, mass0 * scale ** 2, k + 1)[0]


def remakes(v, f, rng):
    """{how: (v, f)} copies of one mesh made in ways no training shape was."""
    import igl
    import trimesh

    out = {}
    for frac, name in ((3, "decimated to a third"), (2, "decimated to a half")):
        d = igl.decimate(np.asfortranarray(v), np.asfortranarray(f.astype(np.int32)), len(f) // frac)
        out[name] = (d[0], d[1])
    out["subdivided"] = trimesh.remesh.subdivide(v, f)
    # anisotropic: stretched along x, decimated there (long thin triangles), stretched back
    s = np.array([4.0, 1.0, 1.0])
    d = igl.decimate(np.asfortranarray(v * s), np.asfortranarray(f.astype(np.int32)), len(f) // 2)
    out["anisotropic"] = (d[0] / s, d[1])
    # non-uniform density: the half above the median height subdivided, the rest decimated
    up = v[f].mean(1)[:, 1] > np.median(v[:, 1])
    vs, fs = trimesh.remesh.subdivide(v, f, face_index=np.flatnonzero(up))
    t = trimesh.Trimesh(vs, fs, process=True)
    out["non-uniform"] = (np.asarray(t.vertices), np.asarray(t.faces))
    noise = 0.003 * np.sqrt(trimesh.Trimesh(v, f, process=False).area)
    out["noisy"] = (v + rng.normal(scale=noise, size=v.shape), f)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    out["turned, rescaled"] = (37.0 * v @ q.T, f)
    return out


def signature(evals, k):
    lam = np.asarray(evals[1:k + 1], float)
    return np.log(np.maximum(lam, 1e-12) / np.arange(1, k + 1))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--k", type=int, default=60, help="eigenvalues computed (signatures use up to this many)")
    ap.add_argument("--every", type=int, default=4, help="remake every n-th training shape")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "spectral_choice.json"))
    args = ap.parse_args()
    from fmatch_cli.io.mesh import load_mesh

    rng = np.random.default_rng(0)
    faust = [os.path.join(args.data, "FAUST_r", "off", f"tr_reg_{i:03d}.off") for i in range(80)]
    with open(os.path.join(args.data, "SMAL_r", "train.txt")) as fh:
        smal = [os.path.join(args.data, "SMAL_r", "off", ln.strip() + ".off") for ln in fh if ln.strip()]
    rows = []  # dict(group, kind, name, subject, evals)
    for kind, files in (("human", faust), ("animal", smal)):
        for n, p in enumerate(files):
            m = load_mesh(p)
            name = os.path.basename(p)[:-4]
            subject = f"faust{n // 10}" if kind == "human" else name
            rows.append(dict(group="training", kind=kind, name=name, subject=subject,
                             evals=evals_of(m.vertices, m.faces, args.k).tolist()))
            if n % args.every == 0:
                for how, (v, f) in remakes(m.vertices, m.faces, rng).items():
                    rows.append(dict(group=how, kind=kind, name=name, subject=subject,
                                     evals=evals_of(v, f, args.k).tolist()))
            print(kind, n, flush=True)
    null = os.path.join(args.data, "SHREC16", "null")
    for name in ("david", "michael", "victoria", "cat", "dog", "horse", "wolf", "centaur"):
        m = load_mesh(os.path.join(null, name + ".off"))
        kind = "human" if name in ("david", "michael", "victoria") else "centaur" if name == "centaur" else "animal"
        rows.append(dict(group="SHREC'16 full (TOSCA)", kind=kind, name=name, subject=name,
                         evals=evals_of(m.vertices, m.faces, args.k).tolist()))
    cc0 = os.path.join(HERE, "..", "examples", "meshes")
    for p in ("human_rest_3k.obj", "human_run01_3k.obj", "full/human_rest.obj", "full/human_run01.obj"):
        m = load_mesh(os.path.join(cc0, p))
        rows.append(dict(group="CC0 MakeHuman", kind="human", name=p, subject="cc0",
                         evals=evals_of(m.vertices, m.faces, args.k).tolist()))
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(rows, fh)
    report(rows)


def report(rows, ks=(10, 20, 30, 40, 60)):
    ref = [r for r in rows if r["group"] == "training"]
    for k in ks:
        R = np.array([signature(r["evals"], k) for r in ref])
        right, total = {}, {}
        for r in rows:
            if r["kind"] == "centaur":
                continue
            keep = np.array([q["subject"] != r["subject"] for q in ref])  # its own subject / shape left out
            d = np.linalg.norm(R[keep] - signature(r["evals"], k), axis=1)
            got = [q["kind"] for q, kk in zip(ref, keep) if kk][int(np.argmin(d))]
            total[r["group"]] = total.get(r["group"], 0) + 1
            right[r["group"]] = right.get(r["group"], 0) + (got == r["kind"])
        print(f"k={k}: " + "; ".join(f"{g} {right[g]}/{total[g]}" for g in total))


if __name__ == "__main__":
    main()
