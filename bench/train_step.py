"""Time one training step of fmatch against a straightforward reference step, in one run.

    python bench/train_step.py [--data DIR] [--repeats 5] [--sample 800]

Both steps: DiffusionNet on two ~5k-vertex shapes, both functional maps (k=200, c=256),
bij/orth/couple/contrast losses, backward, Adam. fmatch: sampled soft maps, one batched
Cholesky solve with a custom backward. Reference: dense n x n soft maps, autograd through a
batched LU solve. Prints medians, the ratio, and both loss values on the same input.
"""
import argparse
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "src"))
from fmatch_cli.nn.losses import dense_pair_loss, pair_loss, sample_shape  # noqa: E402
from fmatch_cli.nn.diffusion_net import ShapeOps  # noqa: E402
from fmatch_cli.nn.model import FMatchModel  # noqa: E402
from fmatch_cli.spectral.preprocess import load_shape  # noqa: E402


def shapes(data):
    files = [os.path.join(data, "FAUST_r", "off", f"tr_reg_{i:03d}.off") for i in (0, 1)]
    if not all(os.path.exists(f) for f in files):  # CC0 fallback: the 3k example humans
        here = os.path.join(os.path.dirname(__file__), "..", "examples", "meshes")
        files = [os.path.join(here, "human_rest_3k.obj"), os.path.join(here, "human_run01_3k.obj")]
    return files


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.environ.get("FMATCH_DATA", os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data")),
                    help="benchmark data folder [default: $FMATCH_DATA]")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sample", type=int, default=800)  # fmatch train's default
    args = ap.parse_args()
    torch.set_num_threads(1)
    files = shapes(args.data)
    ops = [ShapeOps.from_shape(load_shape(f, 200, None)[1]) for f in files]
    ox, oy = ops
    print(f"shapes: {files[0]} ({ox.n} v), {files[1]} ({oy.n} v); k=200 c=256; torch threads 1")
    torch.manual_seed(0)
    model = FMatchModel()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(0)

    def fast_loss():
        F_x, F_y = model.features(ox), model.features(oy)
        C_xy, C_yx = model.fmaps(F_x, F_y, ox, oy)
        return pair_loss(F_x, F_y, C_xy, C_yx, sample_shape(ox, args.sample, gen),
                         sample_shape(oy, args.sample, gen))[0]

    def ref_loss():
        F_x, F_y = model.features(ox), model.features(oy)
        s = model.solver
        A_x, A_y = ox.evecs_trans @ F_x, oy.evecs_trans @ F_y
        C_xy = s.reference(A_x, A_y, ox.evals, oy.evals)
        C_yx = s.reference(A_y, A_x, oy.evals, ox.evals)
        return dense_pair_loss(F_x, F_y, C_xy, C_yx, ox, oy)[0]

    def step(fn):
        t = time.perf_counter()
        loss = fn()
        opt.zero_grad()
        loss.backward()
        opt.step()
        return time.perf_counter() - t

    # loss values on the same weights and input (no optimiser step in between)
    with torch.no_grad():
        ref_val = float(ref_loss())
        fast_vals = [float(fast_loss()) for _ in range(5)]
    times = {"fmatch": [], "reference": []}
    step(fast_loss)
    for _ in range(args.repeats):  # interleaved so both see the same machine state
        times["fmatch"].append(step(fast_loss))
        times["reference"].append(step(ref_loss))
    med = {k: statistics.median(v) for k, v in times.items()}
    fv = statistics.mean(fast_vals)
    print(f"loss on the same input: reference {ref_val:.2f}, fmatch {fv:.2f} "
          f"(mean of 5 samples, spread {min(fast_vals):.2f}-{max(fast_vals):.2f}; {100 * (fv / ref_val - 1):+.1f}%)")
    print(f"median step seconds over {args.repeats}: fmatch {med['fmatch']:.3f}, reference {med['reference']:.3f}, "
          f"ratio {med['reference'] / med['fmatch']:.1f}x")


if __name__ == "__main__":
    main()
