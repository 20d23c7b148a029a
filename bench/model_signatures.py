"""Write the model choice's reference spectra: src/fmatch_cli/models/signatures.json.

    FMATCH_DATA=/path/to/data python bench/model_signatures.py [--eigenvalues 30]

For each shipped whole-shape model, the first unit-area Laplacian eigenvalues (fmatch's own
spectral stage) of the shapes it was trained on: faust, the 80 FAUST_r training shapes
(tr_reg_000-079); smal, the 32 SMAL_r training shapes (train.txt). `--model auto` sends two
whole shapes to the model whose training spectra are nearest (matching/model_choice.py). The
file holds numbers only, no mesh.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "src"))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(HERE, "..", "..", "shared", "data")))
    ap.add_argument("--eigenvalues", type=int, default=30, help="non-zero eigenvalues stored per shape")
    ap.add_argument("--out", default=None, help="[default: the package's models/signatures.json]")
    args = ap.parse_args()
    if not os.path.isdir(args.data):
        sys.exit(f"benchmark data not found at {args.data}: set FMATCH_DATA or --data")
    from fmatch_cli.io.map_files import atomic_output
    from fmatch_cli.matching.model_choice import SIGNATURES
    from fmatch_cli.spectral.preprocess import load_shape

    with open(os.path.join(args.data, "SMAL_r", "train.txt")) as fh:
        smal = [os.path.join(args.data, "SMAL_r", "off", ln.strip() + ".off") for ln in fh if ln.strip()]
    training = {"faust": [os.path.join(args.data, "FAUST_r", "off", f"tr_reg_{i:03d}.off") for i in range(80)],
                "smal": smal}
    models = {}
    for name, files in training.items():
        models[name] = []
        for n, path in enumerate(files):
            spectral = load_shape(path, args.eigenvalues + 1)[1]
            models[name].append([round(float(x), 6) for x in spectral.evals])
            print(f"{name} {n + 1}/{len(files)}", flush=True)
    doc = {"about": "first unit-area Laplacian eigenvalues of each model's training shapes "
                    "(bench/model_signatures.py): faust FAUST_r tr_reg_000-079, smal SMAL_r train.txt",
           "models": models}
    out = args.out or SIGNATURES
    with atomic_output(out, ".json") as tmp:
        with open(tmp, "w") as fh:
            json.dump(doc, fh, separators=(",", ":"))
    print(f"wrote {os.path.abspath(out)}")


if __name__ == "__main__":
    main()
