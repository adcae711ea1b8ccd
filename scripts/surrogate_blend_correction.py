"""Can a U-Net correct the blending of the two neighbouring solver directions? (docs/wind.md,
"What limits the fit").

Blending the library's fields at the training directions on either side of a held-out one
misses it by about a third (``gatetrace wind train-surrogate``'s ``blend_rel_rmse``). This
trains the surrogate's own U-Net (``gatetrace.wind.surrogate``: its inputs, direction
features, rotations and mirrors, group normalisation) on a different task: given the blend of
the fields 15° on either side of a direction (as extra input channels) it predicts the
direction's field minus that blend, its last layer started at zero, so that it starts from
the blend itself. Trained on the training directions whose neighbours on both sides are
training directions too (with every 4th direction held out: 45°, 105°, …, 345°, in their 8
images), it is scored on the held-out ones, their blend of the same two neighbours as input,
averaged over their 8 images, with the module's error: relative RMSE over the fluid nodes of
the flight levels. A correction that carried from one direction to another would bring the
held-out error below the blend's.

Usage: ``python scripts/surrogate_blend_correction.py [--library FILE] [--steps 600]
[--every 100] [--width 16] [--depth 4] [--threads 1] [--seed 0]`` (the shipped library by
default; on the 2-core VM about 3 minutes per 100 steps with the other core busy).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from gatetrace.wind import surrogate as S
from gatetrace.wind.library import FieldLibrary

SHIPPED = "src/gatetrace/data/wind_manhattan-seed0.npz"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--library", default=SHIPPED)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--every", type=int, default=100, help="steps between evaluations")
    ap.add_argument("--width", type=int, default=16)
    ap.add_argument("--depth", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if min(args.steps, args.every, args.width, args.depth, args.threads) < 1:
        ap.error("--steps, --every, --width, --depth and --threads must be at least 1")
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    lib = FieldLibrary.load(args.library)
    d_all, _, n, _, nz = lib.mean.shape
    nz1, depth = nz - 1, args.depth
    hold = list(range(1, d_all, 4))
    train = [d for d in range(d_all) if d not in hold]
    x_all = S._inputs(lib.solid, np.radians(lib.angles_deg), depth)
    y_all = S._targets(lib.mean, depth)

    def blend(d: int) -> np.ndarray:  # the mean of the fields on either side
        return 0.5 * (y_all[(d - 1) % d_all] + y_all[(d + 1) % d_all])

    def images(d: int):  # the direction's 8 rotations and mirrors: inputs, blend, field
        for flip in (False, True):
            for k in range(4):
                xt, bt = S._transform(x_all[d], blend(d), k, flip, nz1)
                _, yt = S._transform(None, y_all[d], k, flip, nz1)
                yield xt, bt, yt, k, flip

    def features(x: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.concatenate([S._features(x[None], True)[0], b], 0)

    fit = [d for d in train if (d - 1) % d_all in train and (d + 1) % d_all in train]
    xs, ys, ms = [], [], []
    for d in fit:
        for xt, bt, yt, _, _ in images(d):
            xs.append(features(xt, bt))
            ys.append(yt - bt)
            ms.append(np.tile((xt[:nz1] < 0.5).astype(np.float32), (3, 1, 1)))
    x, y, m = (torch.from_numpy(np.stack(a)) for a in (xs, ys, ms))
    print(f"trained on {[float(lib.angles_deg[d]) for d in fit]} ({len(x)} samples), held out "
          f"{[float(lib.angles_deg[d]) for d in hold]}")  # fmt: skip
    net = S._net(x.shape[1], y.shape[1], args.width, depth, True)
    torch.nn.init.zeros_(net.out.weight)
    torch.nn.init.zeros_(net.out.bias)
    opt = torch.optim.Adam(net.parameters(), 2e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps)
    gen = torch.Generator().manual_seed(args.seed)
    flight = lib.z_levels() <= float(lib.meta.get("ceiling_m", 60.96)) + lib.dx
    mask = (lib.solid == 0) & flight[None, None, :]

    def held_out() -> tuple[list[float], list[float]]:
        net.eval()
        errs, berrs = [], []
        with torch.no_grad():
            for d in hold:
                preds = [
                    S._untransform(net(torch.from_numpy(features(xt, bt)[None]))[0].numpy() + bt,
                                   k, f, nz1)
                    for xt, bt, _, k, f in images(d)
                ]  # fmt: skip
                pred = S._fields(np.mean(preds, 0)[None], n, nz, lib.solid)[0][:, mask]
                base = S._fields(blend(d)[None], n, nz, lib.solid)[0][:, mask]
                true = lib.mean[d][:, mask]
                errs.append(float(np.linalg.norm(pred - true) / np.linalg.norm(true)))
                berrs.append(float(np.linalg.norm(base - true) / np.linalg.norm(true)))
        net.train()
        return errs, berrs

    t0 = time.perf_counter()
    print("| step | training loss | held-out relative RMSE | blending | s |")
    print("|---|---|---|---|---|")
    errs, berrs = held_out()
    print(f"| 0 | – | {np.mean(errs):.3f} | {np.mean(berrs):.3f} | 0 |")
    for step in range(1, args.steps + 1):
        idx = torch.randint(len(x), (8,), generator=gen)
        loss = (((net(x[idx]) - y[idx]) ** 2) * m[idx]).sum() / m[idx].sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % args.every == 0 or step == args.steps:
            errs, berrs = held_out()
            print(f"| {step} | {loss.item():.5f} | {np.mean(errs):.3f} | {np.mean(berrs):.3f} "
                  f"| {time.perf_counter() - t0:.0f} |", flush=True)  # fmt: skip
    print("per held-out direction:", ", ".join(
        f"{lib.angles_deg[d]:g}° {e:.3f} (blend {b:.3f})"
        for d, e, b in zip(hold, errs, berrs, strict=True)
    ))  # fmt: skip


if __name__ == "__main__":
    main()
