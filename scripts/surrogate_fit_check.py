"""How far the wind surrogate's U-Net fits the solver's fields it is trained on (docs/wind.md,
"What limits the fit").

``--memorise``: train the surrogate's network on nothing but the 8 rotations/mirrors of one
library direction and print its relative error on those 8 fields as it trains (the same
inputs, targets, baseline and loss as ``gatetrace wind train-surrogate``; random batches of 8,
Adam with cosine decay). ``--model FILE``: for a trained surrogate, the relative error over the
fluid nodes of the flight layer on its training and held-out directions, also after smoothing
the error horizontally (σ in cells), which shows at what scale the misfit lies.

    python scripts/surrogate_fit_check.py --memorise 0 --steps 750 [--width 16 --depth 3 --norm]
    python scripts/surrogate_fit_check.py --memorise 0 --steps 750 --norm --precision float32 \
        --extra coords|attention

``--extra``: the same network given what it might lack: ``coords``, two more input channels
holding each node's x and y (−1 … 1); ``attention``, two transformer layers (pre-norm, 4 heads,
learned position embeddings) over the nodes of the U-Net's coarsest stage, added to its output
there, so that every node sees the whole city.
    python scripts/surrogate_fit_check.py --model wind_surrogate.pt

``--train-on all|even --steps N``: train the surrogate (``train_surrogate``, its own loop) on all
the directions but the held-out ones (every 4th, offset 1: 15°, 75°, …), or on the even ones
only (every 30°), for about N optimiser steps, and print the error on the same held-out
directions. ``even`` drops the training directions 45°, 105°, 165°, 225°, 285° and 345°: each of
them is, under the square's rotations and mirrors, a held-out direction's own angle to the
street grid on a turned or mirrored city (105°, 165°, 285° and 345° that of 15°, 75°, 195° and
255°; 45° and 225° that of 135° and 315°). Whether the error grows without them says whether the
network learns the flow around buildings at an angle (which more cities would teach) or mostly
blends the directions on either side.
    python scripts/surrogate_fit_check.py --train-on even --steps 1800 --norm --depth 4 \
        --precision float32
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from gatetrace.wind import surrogate as S
from gatetrace.wind.library import FieldLibrary, shipped_library_path


def memorise(lib: FieldLibrary, d: int, a: argparse.Namespace) -> None:
    import torch

    torch.manual_seed(0)
    nz = lib.solid.shape[2]
    x_all = S._inputs(lib.solid, np.radians(lib.angles_deg), a.depth)
    y_all = S._targets(lib.mean, a.depth)
    pairs = [
        S._transform(x_all[d], y_all[d], k, f, nz - 1) for f in (False, True) for k in range(4)
    ]
    x_np, y_np = np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
    base = torch.from_numpy(S._baseline(x_np, S._along_wind_profile(x_np, y_np)))
    x, y = torch.from_numpy(S._features(x_np, True)), torch.from_numpy(y_np)
    fluid = (x[:, : nz - 1] < 0.5).repeat(1, 3, 1, 1)
    net = _network(x.shape[1], y.shape[1], a, lib.solid.shape[0])
    bf16 = a.precision == "bfloat16"
    if bf16:
        net = net.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(net.parameters(), lr=a.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, a.steps, eta_min=0.05 * a.lr)
    gen = torch.Generator().manual_seed(0)

    def run(xb: torch.Tensor) -> torch.Tensor:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            return net(xb.to(memory_format=torch.channels_last) if bf16 else xb).float()

    t0 = time.perf_counter()
    print(f"direction {lib.angles_deg[d]:g}°, 8 images; step, relative error, seconds")
    for s in range(a.steps):
        idx = torch.randint(len(x), (8,), generator=gen)
        loss = ((run(x[idx]) - (y[idx] - base[idx]))[fluid[idx]] ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if (s + 1) % max(1, a.steps // 8) == 0:
            with torch.no_grad():
                err = torch.linalg.norm((run(x) + base - y)[fluid]) / torch.linalg.norm(y[fluid])
            print(f"{s + 1:6d} {float(err):.3f} {time.perf_counter() - t0:7.0f}")


def _network(in_ch: int, out_ch: int, a: argparse.Namespace, n: int):
    """The module's U-Net, or it with ``a.extra`` (module docstring); ``n``: the grid side."""
    import torch
    from torch import nn

    base = S._net(in_ch + (2 if a.extra == "coords" else 0), out_ch, a.width, a.depth, a.norm)
    if a.extra == "coords":

        class WithCoords(nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.b = base

            def forward(self, x: torch.Tensor) -> torch.Tensor:
                b, _, p, _ = x.shape
                g = torch.linspace(-1, 1, p, dtype=x.dtype)
                gx = g[None, None, :, None].expand(b, 1, p, p)
                gy = g[None, None, None, :].expand(b, 1, p, p)
                return self.b(torch.cat([x, gx, gy], 1))

        return WithCoords()
    if a.extra == "attention":
        ch = a.width * 2**a.depth
        side = S._pad(n, a.depth) // 2**a.depth

        class WithAttention(nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.b = base
                layer = nn.TransformerEncoderLayer(ch, 4, 2 * ch, 0.0, batch_first=True,
                                                   norm_first=True)  # fmt: skip
                self.t = nn.TransformerEncoder(layer, 2, enable_nested_tensor=False)
                self.pos = nn.Parameter(torch.zeros(1, side * side, ch))

            def forward(self, x: torch.Tensor) -> torch.Tensor:
                u, skips, h = self.b, [], x
                for i, enc in enumerate(u.down):
                    h = enc(u.pool(h) if i else h)
                    skips.append(h)
                b, c, p, q = h.shape
                tok = h.flatten(2).transpose(1, 2) + self.pos
                h = h + (self.t(tok) - tok).transpose(1, 2).reshape(b, c, p, q)
                for i in reversed(range(a.depth)):
                    h = u.merge[i](torch.cat([u.ups[i](h), skips[i]], 1))
                return u.out(h)

        return WithAttention()
    return base


def error_scale(lib: FieldLibrary, model: str) -> None:
    from scipy import ndimage

    fields, blob = S.predict_fields(model, lib.angles_deg)
    if (
        lib.meta.get("city_digest") != blob.get("city_digest")
        or lib.solid.shape != fields.shape[2:]
    ):
        raise SystemExit(
            "--model needs the library of the model's own city and lattice; for another city "
            "use `gatetrace wind evaluate-surrogate --model FILE --library FILE`"
        )
    trained = np.asarray(blob["report"]["train_directions"])
    fl = lib.solid == 0
    mask = fl & (lib.z_levels() <= 60.96 + lib.dx)[None, None, :]
    print("directions  unsmoothed  σ=1  σ=2  σ=4 (cells; relative to the field's norm)")
    for name, train in (("training", True), ("held out", False)):
        rows = []
        for d in range(lib.num_directions):
            if bool(np.isclose(lib.angles_deg[d], trained).any()) != train:
                continue
            e = np.where(fl, fields[d] - lib.mean[d], 0.0)
            norm = np.linalg.norm(lib.mean[d][:, mask])
            rows.append(
                [np.linalg.norm(e[:, mask]) / norm]
                + [
                    np.linalg.norm(ndimage.gaussian_filter(e, (0, s, s, 0))[:, mask]) / norm
                    for s in (1, 2, 4)
                ]
            )
        if rows:  # (a model trained on every direction has none held out)
            print(f"{name:10s}  " + "  ".join(f"{v:.3f}" for v in np.mean(rows, axis=0)))


def train_on(lib: FieldLibrary, subset: str, a: argparse.Namespace) -> None:
    d = lib.num_directions
    if d % 4:
        raise SystemExit(f"--train-on needs a library of 4k directions, got {d}")
    keep = [i for i in range(d) if i % 4 == 1 or subset == "all" or i % 2 == 0]
    sub = FieldLibrary(lib.mean[keep], lib.rms[keep], lib.solid, lib.angles_deg[keep], lib.meta)
    every = 4 if subset == "all" else 3  # the held-out ones are every 3rd of the even subset
    samples = 8 * (len(keep) - d // 4)
    epochs = max(1, round(a.steps * a.batch / samples))
    # the plain network: 8 images a direction (a canonical one is one sample)
    cfg = S.SurrogateConfig(width=a.width, depth=a.depth, norm=a.norm, lr=a.lr, epochs=epochs,
                            batch=a.batch, holdout_every=every, holdout_offset=1,
                            precision=a.precision, threads=a.threads,
                            canonical=False)  # fmt: skip
    t0 = time.perf_counter()
    rep = S.train_surrogate(
        sub, cfg, log=lambda e, loss: print(f"epoch {e + 1}/{epochs} loss {loss:.4f}")
        if (e + 1) % max(1, epochs // 10) == 0 else None,
    )  # fmt: skip
    print(f"trained on {rep['train_directions']} ({samples} samples, {epochs} epochs, "
          f"{time.perf_counter() - t0:.0f} s)")  # fmt: skip
    for h in rep["held_out"]:
        print(f"held out {h['angle_deg']:5g}°: {h['surrogate_rel_rmse']:.3f} "
              f"(blending {h['blend_rel_rmse']:.3f})")  # fmt: skip
    print(f"mean {rep['mean_surrogate_rel_rmse']:.3f} (blending {rep['mean_blend_rel_rmse']:.3f})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--library", default=None, help="library file (default: the shipped one)")
    ap.add_argument("--memorise", type=int, default=None, help="library direction index")
    ap.add_argument("--model", default=None, help="a trained surrogate (.pt)")
    ap.add_argument(
        "--train-on",
        choices=("all", "even"),
        default=None,
        help="train on these directions, test on the held-out ones (docstring)",
    )
    ap.add_argument("--steps", type=int, default=750)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--width", type=int, default=16)
    ap.add_argument("--depth", type=int, default=3)
    ap.add_argument("--norm", action="store_true")
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--precision", choices=("float32", "bfloat16"), default="bfloat16")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--extra", choices=("coords", "attention"), default=None,
                    help="memorise with this added to the network (module docstring)")  # fmt: skip
    a = ap.parse_args()
    if sum(v is not None for v in (a.memorise, a.model, a.train_on)) != 1:
        ap.error("give one of --memorise DIRECTION, --model FILE or --train-on all|even")
    from gatetrace._threads import set_compute_threads

    set_compute_threads(a.threads)
    lib = FieldLibrary.load(a.library or shipped_library_path("manhattan-seed0"))
    if a.memorise is not None:
        memorise(lib, a.memorise, a)
    elif a.train_on is not None:
        train_on(lib, a.train_on, a)
    else:
        error_scale(lib, a.model)


if __name__ == "__main__":
    main()
