"""A learned surrogate of the flow solver (the paper's approach): a convolutional autoencoder.

Input, on the library's horizontal grid (padded to a multiple of 2^depth): the building layout as
one occupancy channel per stored z-level (1 = building), plus the global direction as two constant
channels (cos θ, sin θ). Output: the mean wind field normalised by the global speed, three
components per z-level (ground layer excluded), as the departure from the mean along-wind
profile of the training fields turned to the direction (``baseline``). The global speed enters as
a scale only, as in the solver library (the fields are speed-invariant). The network is an
encoder–decoder with ``depth`` stride-2 stages and skip connections (a U-Net, optionally with
group normalisation), trained with a mean-squared error on fluid nodes.

Data: the solver's fields of the training directions, each also rotated by multiples of 90° and
mirrored (the lattice, the domain and the boundary conditions are symmetric under these maps, so
the rotated city with the rotated direction has the rotated field); fields of held-out directions
and all their images are kept out of training. The report gives the relative RMSE
``‖pred − true‖ / ‖true‖`` over the fluid nodes of the flight layer (the levels up to one spacing
above the ceiling; the loss takes every level) for each held-out direction, next to the error of
the library's own linear blending of the two neighbouring training directions, and the inference
time.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from gatetrace import __version__, _io
from gatetrace._device import check_device_name, resolve_device
from gatetrace._fields import check_fields
from gatetrace._threads import set_compute_threads
from gatetrace.errors import GatetraceError, counted
from gatetrace.wind.library import FieldLibrary, _inconsistency

__all__ = [
    "SurrogateConfig",
    "load_model",
    "load_tensors",
    "predict_fields",
    "surrogate_library",
    "train_surrogate",
]

#: Optimiser steps of a training that gives neither ``steps`` nor ``epochs`` (docs/wind.md: the
#: canonical network's held-out error after 1,800 steps was that of twice as many).
DEFAULT_STEPS = 1800

#: Layout version of a saved surrogate (tensors plus a JSON ``info`` string; read without pickles).
MODEL_FORMAT = 2


@dataclass(frozen=True)
class SurrogateConfig:
    """Training settings of the surrogate."""

    width: int = 16
    """Channels of the first stage (doubled at each down-sampling stage)."""
    depth: int = 4
    """Stride-2 down-sampling stages of the U-Net (each doubles the receptive field)."""
    steps: int | None = None
    """Optimiser steps of the training, over which the cosine schedule runs (the last pass over
    the training set stops part-way where they end there); None: ``epochs`` passes, or
    :data:`DEFAULT_STEPS` where neither is given. Steps, unlike epochs, mean the same training
    whatever the number of samples (``canonical``, ``augment``, more cities)."""
    epochs: int | None = None
    """Passes over the training set instead of ``steps`` (give one of the two)."""
    batch: int = 8
    """Samples per optimiser step."""
    lr: float = 2e-3
    """Adam learning rate (cosine-decayed to 5 % of it)."""
    holdout_every: int = 4
    """Every k-th library direction (offset ``holdout_offset``) is held out for evaluation."""
    holdout_offset: int = 1
    """Offset of the held-out directions."""
    augment: bool = True
    """Train also on the 8 rotations/mirrors of each training sample."""
    seed: int = 0
    """Seed of the initial weights and the batch order."""
    modulated: bool = True
    """Also feed the occupancy multiplied by cos θ, sin θ, cos 2θ and sin 2θ (and cos 2θ, sin 2θ
    themselves), so that the first layer's filters on the buildings can depend on the direction
    (a plain constant channel can only add to them)."""
    baseline: bool = True
    """Predict the departure from the training fields' mean along-wind profile turned to the
    direction (the horizontally averaged wind per level), not the field itself."""
    norm: bool = True
    """Group normalisation (up to 8 groups) after every convolution of the U-Net's blocks."""
    canonical: bool = True
    """Turn every sample, in training and prediction, by the one rotation/mirror of the square
    that brings its wind direction into [0°, 45°] from +x (exact on the grid), and the
    prediction back: the network then learns the flow for one sector of directions, on the city
    in up to 8 poses, not the same flow in 8 orientations. The 8 images of a sample are then one
    sample; ``augment`` adds the second image of a direction on the sector's edges (0°, 45°),
    and a prediction there is the mean of both."""
    precision: str = "float32"
    """Training arithmetic: 'float32', or 'bfloat16' (autocast; weights, loss and optimiser stay
    float32), about 2× faster on CPUs with bfloat16 units (AVX-512 BF16, AMX)."""
    threads: int = 1
    """Torch CPU threads."""
    device: str = "cpu"
    """Where to train: 'cpu', 'cuda', 'cuda:N' or 'auto' (CUDA when there is one). The saved
    model runs on the CPU either way."""

    def __post_init__(self) -> None:
        # NumPy numbers as Python ones (json.dumps of the training key and of the model's info
        # refused a np.int64), then each field's kind (a width of '4' or 2.5 epochs were a
        # TypeError from a comparison or from range())
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.bool_ | np.integer | np.floating):
                object.__setattr__(self, f.name, value.item())
        check_fields(SurrogateConfig, {f.name: getattr(self, f.name) for f in fields(self)},
                     "surrogate")  # fmt: skip

    def validate(self) -> None:
        for name, value, ok, need in (
            ("width", self.width, self.width >= 4, "≥ 4"),
            ("steps", self.steps, self.steps is None or self.steps >= 1, "≥ 1"),
            ("epochs", self.epochs, self.epochs is None or self.epochs >= 1, "≥ 1"),
            ("batch", self.batch, self.batch >= 1, "≥ 1"),
            ("lr", self.lr, self.lr > 0, "> 0"),
            # (as set_compute_threads refuses it, but only once the library was read: a missing
            # one was said to need a build first, and the build's end then met this refusal)
            ("threads", self.threads, 1 <= self.threads <= 1024, "in [1, 1024]"),
        ):
            if not ok:  # (NaN fails the lr test too)
                raise GatetraceError(f"surrogate {name} must be {need}, got {value}")
        if self.steps is not None and self.epochs is not None:
            raise GatetraceError(
                f"give the surrogate training's length as steps or as epochs, not both (got "
                f"steps={self.steps}, epochs={self.epochs})"
            )
        if self.precision not in ("float32", "bfloat16"):
            raise GatetraceError(
                f"surrogate precision must be 'float32' or 'bfloat16', got {self.precision!r}"
            )
        if not 1 <= self.depth <= 5:
            raise GatetraceError(f"surrogate depth must be 1 to 5, got {self.depth}")
        check_device_name("surrogate", self.device)
        if self.holdout_every == 1 or self.holdout_every < 0:
            raise GatetraceError(
                f"surrogate holdout_every must be 0 (none) or ≥ 2, got {self.holdout_every}"
            )

    def total_steps(self, samples: int) -> int:
        """Optimiser steps of a training on ``samples`` samples."""
        if self.epochs is not None:
            return self.epochs * math.ceil(samples / self.batch)
        return DEFAULT_STEPS if self.steps is None else self.steps


def _epoch_plan(steps: int, per_epoch: int) -> list[int]:
    """Optimiser steps of each pass over the training set: ``per_epoch`` in every pass but the
    last, which takes what is left of ``steps``."""
    full, rest = divmod(steps, per_epoch)
    return [per_epoch] * full + ([rest] if rest else [])


def _net(in_ch: int, out_ch: int, width: int, depth: int, norm: bool = False):
    import torch
    from torch import nn

    def conv(a: int, b: int) -> list[nn.Module]:
        layers: list[nn.Module] = [nn.Conv2d(a, b, 3, padding=1)]
        if norm:
            layers.append(nn.GroupNorm(math.gcd(8, b), b))
        return [*layers, nn.GELU()]

    def block(a: int, b: int) -> nn.Sequential:
        return nn.Sequential(*conv(a, b), *conv(b, b))

    class UNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            w = [width * 2**i for i in range(depth + 1)]
            self.down = nn.ModuleList(
                [block(in_ch, w[0])] + [block(w[i], w[i + 1]) for i in range(depth)]
            )
            self.ups = nn.ModuleList(
                [nn.ConvTranspose2d(w[i + 1], w[i], 2, stride=2) for i in range(depth)]
            )
            self.merge = nn.ModuleList([block(2 * w[i], w[i]) for i in range(depth)])
            self.pool = nn.AvgPool2d(2)
            self.out = nn.Conv2d(w[0], out_ch, 1)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            skips = []
            h = x
            for i, enc in enumerate(self.down):
                h = enc(self.pool(h) if i else h)
                skips.append(h)
            for i in reversed(range(depth)):
                h = self.merge[i](torch.cat([self.ups[i](h), skips[i]], 1))
            return self.out(h)

    return UNet()


def _pad(n: int, depth: int) -> int:
    m = 2**depth
    return int(math.ceil(n / m) * m)


def _inputs(solid: np.ndarray, angles_rad: np.ndarray, depth: int) -> np.ndarray:
    """``[B, nz-1+2, P, P]`` float32 inputs for directions ``angles_rad``; P padded size."""
    n, _, nz = solid.shape
    p = _pad(n, depth)
    occ = np.ones((nz - 1, p, p), dtype=np.float32)  # padding counts as building (no flow)
    occ[:, :n, :n] = np.moveaxis(solid[:, :, 1:], 2, 0)
    out = np.empty((len(angles_rad), nz + 1, p, p), dtype=np.float32)
    for b, th in enumerate(angles_rad):
        out[b, : nz - 1] = occ
        out[b, nz - 1] = math.cos(th)
        out[b, nz] = math.sin(th)
    return out


def _targets(mean: np.ndarray, depth: int) -> np.ndarray:
    """``[D, 3 (nz-1), P, P]`` from library fields ``[D, 3, n, n, nz]`` (ground layer dropped)."""
    d, _, n, _, nz = mean.shape
    p = _pad(n, depth)
    out = np.zeros((d, 3 * (nz - 1), p, p), dtype=np.float32)
    f = mean[..., 1:]  # [D, 3, n, n, nz-1]
    out[:, :, :n, :n] = np.moveaxis(f, 4, 2).reshape(d, 3 * (nz - 1), n, n)
    return out


def _features(x: np.ndarray, modulated: bool) -> np.ndarray:
    """Network inputs from base inputs ``x`` ``[B, nz-1+2, P, P]`` (occupancy, cos θ, sin θ)."""
    if not modulated:
        return x
    occ = x[:, :-2]
    c, s = x[:, -2:-1], x[:, -1:]
    c2, s2 = c * c - s * s, 2.0 * c * s
    return np.concatenate([x, occ * c, occ * s, occ * c2, occ * s2, c2, s2], axis=1).astype(
        np.float32
    )


def _baseline(x: np.ndarray, profile: np.ndarray | None) -> np.ndarray:
    """The wind ``profile[k] · (cos θ, sin θ, 0)`` per level, shaped like the targets, for base
    inputs ``x`` ``[B, nz-1+2, P, P]`` (last two channels cos θ, sin θ); 0 without a profile."""
    nz1 = (x.shape[1] - 2) if profile is None else len(profile)
    out = np.zeros((x.shape[0], 3 * nz1, *x.shape[2:]), dtype=np.float32)
    if profile is not None:
        prof = np.asarray(profile, dtype=np.float32)[None, :, None, None]
        out[:, :nz1] = prof * x[:, -2:-1]
        out[:, nz1 : 2 * nz1] = prof * x[:, -1:]
    return out


def _fields(pred: np.ndarray, n: int, nz: int, solid: np.ndarray) -> np.ndarray:
    """Network outputs ``[D, 3 (nz-1), P, P]`` back to library fields ``[D, 3, n, n, nz]``."""
    d = pred.shape[0]
    f = pred[:, :, :n, :n].reshape(d, 3, nz - 1, n, n)
    out = np.zeros((d, 3, n, n, nz), dtype=np.float32)
    out[..., 1:] = np.moveaxis(f, 2, 4)
    out[:, :, solid.astype(bool)] = 0.0
    return out


def _transform(x: np.ndarray | None, y: np.ndarray | None, k: int, flip: bool, nz1: int):
    """Rotate a sample by ``k`` × 90° (counter-clockwise) and optionally mirror x → −x.

    ``x``: ``[C, P, P]`` inputs (last two channels cos θ, sin θ); ``y``: ``[3 nz1, P, P]``;
    either may be None (returned as None). Grids are indexed [i (x), j (y)], so a CCW rotation
    of the picture is ``rot90`` on axes (0, 1) of the spatial grid, and the vectors rotate with
    it. The mirror comes first: the direction θ becomes ``(180° − θ if flip else θ) + 90° k``.
    """
    if x is not None:
        x = x.copy()
    if y is not None:
        y = y.reshape(3, nz1, *y.shape[1:]).copy()
    if flip:
        if x is not None:
            x = x[:, ::-1, :]
            x[-2] = -x[-2]
        if y is not None:
            y = y[:, :, ::-1, :]
            y[0] = -y[0]
    for _ in range(k % 4):
        if x is not None:
            x = np.rot90(x, 1, axes=(1, 2))
            c, s = x[-2].copy(), x[-1].copy()
            x[-2], x[-1] = -s, c
        if y is not None:
            y = np.rot90(y, 1, axes=(2, 3))
            u, v = y[0].copy(), y[1].copy()
            y[0], y[1] = -v, u
    return (
        None if x is None else np.ascontiguousarray(x),
        None if y is None else np.ascontiguousarray(y.reshape(3 * nz1, *y.shape[2:])),
    )


def _untransform(y: np.ndarray, k: int, flip: bool, nz1: int) -> np.ndarray:
    """The inverse of :func:`_transform` ``(k, flip)`` on outputs ``y`` ``[3 nz1, P, P]``."""
    _, y = _transform(None, y, -k % 4, False, nz1)
    if flip:
        _, y = _transform(None, y, 0, True, nz1)
    return y


def _home(a: np.ndarray, k: int, flip: bool, inverse: bool, n: int) -> np.ndarray:
    """Grid ``a`` ``[C, P, P]``, turned by :func:`_transform` ``(k, flip)`` (or its inverse)
    from one whose city fills the corner ``[:n, :n]`` (the padding after it), shifted so that
    the city fills that corner again: the padding then lies after the city in every pose, and
    a turned city's inputs are those of the turned city itself."""
    p = a.shape[-1]
    mark = np.zeros((3, p, p), dtype=np.float32)  # a 1 in the city's first cell, in the one
    mark[2, 0, 0] = 1.0  # channel that no turn changes (an output's w; an input's occupancy)
    if inverse:
        mark = _untransform(mark, k, flip, 1)
    else:
        mark, _ = _transform(mark[::-1], None, k, flip, 1)
        mark = mark[::-1]
    i, j = (int(v) for v in np.argwhere(mark[2] == 1.0)[0])
    # the first cell went to the start (0) or the end (p - 1) of each axis; from the end the
    # city runs backwards, so it starts n - 1 before it
    shift = (-(i - (n - 1) if i else 0), -(j - (n - 1) if j else 0))
    return np.roll(a, shift, axis=(1, 2)) if any(shift) else a


def _canonical_images(theta_rad: float, both: bool = True) -> list[tuple[int, bool]]:
    """The rotations/mirrors ``(k, flip)`` of :func:`_transform` that turn direction θ into
    the sector [0°, 45°]: one, or on its edges (0°, 45° and their images) two; with ``both``
    off, the first only."""
    deg = math.degrees(theta_rad)
    out = []
    for flip in (False, True):
        for k in range(4):
            phi = ((180.0 - deg if flip else deg) + 90.0 * k) % 360.0
            if phi > 360.0 - _EDGE_DEG:
                phi -= 360.0
            if -_EDGE_DEG <= phi <= 45.0 + _EDGE_DEG:
                out.append((k, flip))
    return out if both else out[:1]


#: Directions within this of the canonical sector's edges count as on them (degrees).
_EDGE_DEG = 1e-6


def _direction(x: np.ndarray) -> float:
    """The direction (radians) of base inputs ``x`` ``[C, P, P]`` (last channels cos θ, sin θ)."""
    return math.atan2(float(x[-1, 0, 0]), float(x[-2, 0, 0]))


def _net_outputs(
    net: Any, x: np.ndarray, modulated: bool, profile: Any, canonical: bool, n: int,
    device: Any = None,
) -> np.ndarray:  # fmt: skip
    """The network's fields (targets' layout, baseline added) for base inputs ``x``
    ``[B, C, P, P]`` of a city of ``n`` × ``n`` cells; ``canonical``: each input turned into the
    sector first, the outputs turned back and averaged over a direction's images."""
    import torch

    nz1 = x.shape[1] - 2
    if not canonical:
        xin = torch.from_numpy(_features(x, modulated))
        pred = net(xin if device is None else xin.to(device)).cpu().numpy()
        return pred + _baseline(x, profile)
    images = [_canonical_images(_direction(xb)) for xb in x]
    pairs = [(xb, k, f) for xb, im in zip(x, images, strict=True) for k, f in im]
    xt = np.stack([_home(_transform(xb, None, k, f, nz1)[0], k, f, False, n) for xb, k, f in pairs])
    xin = torch.from_numpy(_features(xt, modulated))
    pred = net(xin if device is None else xin.to(device)).cpu().numpy() + _baseline(xt, profile)
    out = np.empty((len(x), *pred.shape[1:]), dtype=np.float32)
    r = 0
    for b, im in enumerate(images):
        out[b] = np.mean(
            [_home(_untransform(pred[r + i], k, f, nz1), k, f, True, n)
             for i, (k, f) in enumerate(im)], 0,
        )  # fmt: skip
        r += len(im)
    return out


def train_surrogate(
    lib: FieldLibrary, cfg: SurrogateConfig | None = None, out: str | Path | None = None,
    log: Any = None, say: Any = None, checkpoint_every_s: float = 60.0,
    more: Sequence[FieldLibrary] = (),
) -> dict[str, Any]:  # fmt: skip
    """Train the surrogate on ``lib`` and evaluate it on held-out directions.

    With ``out``, the training is resumable: at the end of an epoch, once ``checkpoint_every_s``
    seconds have passed since the last one, its whole state (weights, optimiser, schedule, batch
    order, losses) is written atomically to ``<out>.partial``; the same call resumes from there,
    with the same result as an uninterrupted run on the CPU, and the file is removed when the
    model is written (the same result needs the same thread count: a resume may change it).
    A ``.partial`` of other settings, another library or another package version is refused.

    Args:
        lib: the solver's field library.
        cfg: training settings.
        out: where to save the model (a ``.pt`` file; written atomically).
        log: optional callable ``log(epoch, loss)``, after every epoch (the last one may be
            part of a pass: ``cfg.steps``).
        say: optional callable ``say(message)``, told the samples, steps and epochs at the
            start, and when the training resumes.
        checkpoint_every_s: seconds between checkpoints (0: after every epoch).
        more: libraries of other cities on the same lattice (grid, levels, spacing), all of
            whose directions are added to the training data (none is held out); the held-out
            directions and the model's city stay ``lib``'s.

    A training with ``out`` holds an exclusive lock (``flock``) on ``<out>.lock`` from its start
    to its end: a second one of the same ``out`` while it trains (which would resume the same
    ``.partial`` and write its checkpoints and model over the first's) is refused with a
    :class:`GatetraceError` naming ``out`` and the process that holds it. The system releases
    the lock when its holder ends, however it ends; the holder removes the file when it ends.

    Returns:
        A report: per held-out direction the surrogate's and the blending baseline's relative
        RMSE, their means, the training time and the inference time for one direction.
    """
    cfg = cfg or SurrogateConfig()
    cfg.validate()
    with _training(out):
        return _train(lib, cfg, out, log, say, checkpoint_every_s, more)


def _train(lib, cfg, out, log, say, checkpoint_every_s, more) -> dict[str, Any]:
    """:func:`train_surrogate`, in its lock."""
    import torch

    device = resolve_device("surrogate", cfg.device)
    set_compute_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    d_all = lib.num_directions
    k = cfg.holdout_every
    hold = [d for d in range(d_all) if k and d % k == cfg.holdout_offset % k]
    train = [d for d in range(d_all) if d not in hold]
    # (both were "a library of 1 directions is too small to hold some out", also where none
    # was held out, and with no word of what to change)
    if len(train) < 2:
        held = f", {len(hold)} of them held out (--holdout-every {k})"
        fix = "; give --holdout-every 0 to hold none out" if hold and d_all >= 2 else ""
        raise GatetraceError(
            f"the surrogate trains on at least 2 directions, and the library holds "
            f"{counted(d_all, 'direction')}{held if hold else ''}: use a library of more "
            f"directions{fix}"
        )
    if k and not hold:
        raise GatetraceError(
            f"--holdout-every {k} from offset {cfg.holdout_offset} holds none of the library's "
            f"{d_all} directions out: give a smaller --holdout-every, or 0 to hold none out"
        )
    nz = lib.solid.shape[2]
    th = np.radians(lib.angles_deg)
    x_all = _inputs(lib.solid, th, cfg.depth)
    y_all = _targets(lib.mean, cfg.depth)
    xs, ys = [], []
    sources = [(x_all, y_all, train)]
    if more:
        _check_more(lib, more)
    for other in more:
        xo = _inputs(other.solid, np.radians(other.angles_deg), cfg.depth)
        sources.append((xo, _targets(other.mean, cfg.depth), range(other.num_directions)))
    for xsrc, ysrc, dirs in sources:
        for d in dirs:
            if cfg.canonical:  # the sample's own image in the sector (both on its edges)
                images = _canonical_images(_direction(xsrc[d]), both=cfg.augment)
            else:
                images = [(k, f) for f in (False, True)[: 1 + cfg.augment]
                          for k in range(4 if cfg.augment else 1)]  # fmt: skip
            for k, flip in images:
                a, b = _transform(xsrc[d], ysrc[d], k, flip, nz - 1)
                if cfg.canonical:
                    a, b = (_home(v, k, flip, False, lib.solid.shape[0]) for v in (a, b))
                xs.append(a)
                ys.append(b)
    x_np, y_np = np.stack(xs), np.stack(ys)
    profile = _along_wind_profile(x_np, y_np) if cfg.baseline else None
    x = torch.from_numpy(_features(x_np, cfg.modulated)).to(device)
    y = torch.from_numpy(y_np - _baseline(x_np, profile)).to(device)
    fluid = (x[:, : nz - 1] < 0.5).repeat(1, 3, 1, 1)  # mask of the outputs at fluid nodes
    net = _net(x.shape[1], y.shape[1], cfg.width, cfg.depth, cfg.norm).to(device)
    bf16 = cfg.precision == "bfloat16"
    last = bf16 and device.type == "cpu"  # oneDNN's bfloat16 convolutions: channels-last
    if last:
        net = net.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    steps = cfg.total_steps(len(xs))
    per_epoch = math.ceil(len(xs) / cfg.batch)
    plan = _epoch_plan(steps, per_epoch)
    epochs = len(plan)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=0.05 * cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    partial = None if out is None else Path(f"{out}.partial")
    record = _training_record(cfg, lib, more, len(xs))
    key = _training_key(record)
    start, losses, before_s = 0, [], 0.0
    if partial is not None and partial.exists():
        state = _load_partial(partial, key, record)
        try:
            net.load_state_dict(state["net"])
            opt.load_state_dict(state["opt"])
            sched.load_state_dict(state["sched"])
            gen.set_state(state["gen"])
        except (RuntimeError, KeyError, TypeError, ValueError) as exc:
            raise GatetraceError(
                f"cannot resume from {partial}: its state does not fit this training "
                f"({_reason(exc)}); remove it to start the training again"
            ) from None
        start, losses = int(state["epoch"]), [float(v) for v in state["losses"]]
        before_s = float(state["train_s"])
        if say is not None:
            say(f"resuming from {partial} after epoch {start} of {epochs}")
    if say is not None:
        say(f"training on {counted(len(xs), 'sample')}: {counted(steps, 'step')}, "
            f"{counted(epochs, 'epoch')} of {per_epoch}")  # fmt: skip
    t0 = time.perf_counter()
    last_ckpt = t0
    for epoch in range(start, epochs):
        perm = torch.randperm(len(xs), generator=gen).to(device)
        tot = torch.zeros((), dtype=torch.float64, device=device)  # no sync per step
        seen = 0
        for s in range(0, min(len(xs), plan[epoch] * cfg.batch), cfg.batch):
            idx = perm[s : s + cfg.batch]
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
                xb = x[idx]
                pred = net(xb.to(memory_format=torch.channels_last) if last else xb)
            m = fluid[idx].float()  # the mean over fluid nodes, by a product (no device sync)
            loss = ((pred.float() - y[idx]) ** 2 * m).sum() / m.sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            tot += loss.detach().double() * len(idx)
            seen += len(idx)
        losses.append(float(tot) / seen)
        if not math.isfinite(losses[-1]):  # its model would predict NaN everywhere
            raise GatetraceError(
                f"the surrogate training diverged: the loss of epoch {epoch + 1} is "
                f"{losses[-1]}; no model was written (lower the learning rate lr, or train "
                "in float32)"
            )
        if log is not None:
            log(epoch, losses[-1])
        now = time.perf_counter()
        if partial is not None and epoch + 1 < epochs and now - last_ckpt >= checkpoint_every_s:
            _save_partial(partial, key, net, opt, sched, gen, epoch + 1, losses,
                          before_s + now - t0, record)  # fmt: skip
            last_ckpt = time.perf_counter()
    train_s = before_s + time.perf_counter() - t0
    net.eval()
    with torch.no_grad():
        _sync(device)
        t1 = time.perf_counter()
        _net_outputs(net, x_all[:1], cfg.modulated, profile, cfg.canonical, lib.solid.shape[0],
                     device)  # fmt: skip
        _sync(device)
        infer_s = time.perf_counter() - t1
        pred = base = None
        if hold:
            xh = x_all[hold]
            pred = _net_outputs(net, xh, cfg.modulated, profile, cfg.canonical,
                                lib.solid.shape[0], device)  # fmt: skip
            base = _baseline(xh, profile)
    report = _evaluate(lib, train, hold, pred, base if profile is not None else None)
    report["train_s"] = round(train_s, 1)
    report["inference_s_one_direction"] = infer_s
    report["final_loss"] = losses[-1]
    report["steps"] = steps
    report["config"] = asdict(cfg)
    report["samples"] = len(xs)
    if more:
        report["more_libraries"] = [
            {"city": o.meta.get("city_name"), "city_digest": o.meta.get("city_digest"),
             "key": o.meta.get("key"), "directions": o.num_directions}
            for o in more
        ]  # fmt: skip
    report["device"] = str(device)
    if start:
        report["resumed_after_epoch"] = start
    if out is not None:
        info = {
            "format": MODEL_FORMAT,
            "config": asdict(cfg),
            "in_ch": int(x.shape[1]),
            "out_ch": int(y.shape[1]),
            "profile": None if profile is None else [float(v) for v in profile],
            "city_digest": lib.meta.get("city_digest"),
            "library_key": lib.meta.get("key"),
            "meta": {k: v for k, v in lib.meta.items() if k != "directions"},
            "report": report,
            "package_version": __version__,
        }
        buf = io.BytesIO()
        torch.save(
            {"state": _cpu_state(net), "solid": torch.from_numpy(lib.solid.astype(np.uint8)),
             "info": json.dumps(info)},
            buf,
        )  # fmt: skip
        _io.atomic_write_bytes(out, buf.getvalue())
        if partial is not None:
            partial.unlink(missing_ok=True)
    return report


@contextlib.contextmanager
def _training(out: str | Path | None) -> Iterator[None]:
    """Hold the exclusive ``flock`` of a training of ``out`` (on ``<out>.lock``, made here, with
    the holder's process id in it) until the block ends, then remove the file (while the lock
    is held: a training that opened it meanwhile finds it removed and takes the lock again on
    the file at the path). Held by another process: refused, naming ``out`` and the holder.
    Nothing without ``out``; where the system offers no locks (Windows, a file system without
    them), nothing is locked. The lock itself is :func:`gatetrace._io.exclusive_lock`."""
    if out is None:
        yield
        return
    lock = Path(f"{out}.lock")

    def busy(fd: int) -> None:
        raise GatetraceError(
            f"the wind surrogate {out} is being trained by another process now "
            f"({_holder(fd)} holds its lock {lock}): wait for it to end, or stop it and "
            f"rerun this command, which resumes from the state it saved in "
            f"{out}.partial (once a minute)"
        )

    def cannot(exc: OSError) -> GatetraceError:
        return GatetraceError(f"cannot write {lock} ({exc.strerror or exc})")

    with _io.exclusive_lock(
        lock, folder=False, busy=busy, create=True, remove=True, cannot=cannot
    ) as fd:
        if fd is not None:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
                os.write(fd, f"{os.getpid()}\n".encode())
        yield


def _holder(fd: int) -> str:
    """The process that holds the lock open as ``fd``, in words (its id, where it wrote it)."""
    try:
        pid = int(os.pread(fd, 32, 0).decode("ascii").strip())
    except (OSError, ValueError):  # (not written yet)
        return "a process"
    return f"process {pid}"


def _sync(device: Any) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _cpu_state(net: Any) -> dict[str, Any]:
    """The weights as contiguous CPU tensors (a saved model loads on any machine)."""
    return {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}


def _lattice(lib: FieldLibrary, what: str) -> tuple[tuple[int, ...], float, str]:
    """A library's grid shape, spacing and city digest; one error if its metadata lacks them."""
    dx, digest = lib.meta.get("dx"), lib.meta.get("city_digest")
    if not isinstance(dx, int | float) or not isinstance(digest, str):
        raise GatetraceError(
            f"{what} has no spacing 'dx' or 'city_digest' in its metadata (make it with "
            "`gatetrace wind build`)"
        )
    return lib.solid.shape, float(dx), digest


def _check_lattice(want: tuple[tuple[int, ...], float], got: tuple[tuple[int, ...], float],
                   what: str) -> None:  # fmt: skip
    """Refuse a library (``what``) whose grid or spacing differ from the wanted ones."""
    if got[0] != want[0] or not math.isclose(got[1], want[1], rel_tol=1e-6):
        raise GatetraceError(
            f"{what} must share the lattice: grid {got[0]} at {got[1]:.4g} m against "
            f"{want[0]} at {want[1]:.4g} m (build it with the same --resolution over a city of "
            "the same size)"
        )


#: Solver settings that only decide when a run stops or what it refuses, not the flow.
_NOT_PHYSICS = frozenset({
    "tol", "max_flowthroughs", "min_windows", "sample_every", "window_flowthroughs",
    "spinup_flowthroughs", "max_mach", "max_footprint_error", "min_cells_ceiling",
})  # fmt: skip


def _physics_differs(a: Any, b: Any) -> list[str]:
    """The solver settings (of two libraries' metadata) that change the flow and differ."""
    if not isinstance(a, dict) or not isinstance(b, dict):
        return [] if a == b else ["the solver settings (one library records none)"]
    keys = (set(a) | set(b)) - _NOT_PHYSICS
    return sorted(k for k in keys if a.get(k) != b.get(k))


def _check_more(lib: FieldLibrary, more: Sequence[FieldLibrary]) -> None:
    """Refuse libraries for more training data of another lattice, of the main city, or of one
    city twice."""
    shape, dx, digest = _lattice(lib, "the library")
    seen = {digest}
    for other in more:
        what = "a library for more training data"
        o_shape, o_dx, o_digest = _lattice(other, what)
        _check_lattice((shape, dx), (o_shape, o_dx), what)
        differ = _physics_differs(lib.meta.get("solver"), other.meta.get("solver"))
        if differ:
            raise GatetraceError(
                f"{what} must be solved with the same physics; it differs in "
                f"{', '.join(differ)} (build it with the same `gatetrace wind build` settings)"
            )
        if o_digest in seen:
            raise GatetraceError(
                f"{what} must be of a city not yet in the data (city digest {o_digest[:12]} "
                "is there already: the main library's directions, or another library's)"
            )
        seen.add(o_digest)


def _training_record(
    cfg: SurrogateConfig, lib: FieldLibrary, more: Sequence[FieldLibrary], samples: int
) -> dict[str, Any]:
    """What a resumed training must share with the one it continues: every setting but the
    thread count and the device, the library and the package version (whose network may
    differ). Its length is its optimiser steps on its ``samples`` however it was given
    (``steps``, ``epochs`` or neither: a training of the default length and the same one given
    as ``--steps 1800``, or as the epochs that make those steps, are one training; each refused
    the other's ``.partial``)."""
    settings = {k: v for k, v in asdict(cfg).items() if k not in ("threads", "device")}
    del settings["epochs"]
    settings["steps"] = cfg.total_steps(samples)
    return {"settings": settings, "library": lib.meta.get("key"),
            "city": lib.meta.get("city_digest"), "format": MODEL_FORMAT, "version": __version__,
            "more": [o.meta.get("key") for o in more]}  # fmt: skip


def _training_key(record: dict[str, Any]) -> str:
    """The key of a :func:`_training_record`, which a ``.partial`` holds."""
    import hashlib

    blob = json.dumps(record, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _record_differences(found: Any, record: dict[str, Any]) -> list[str]:
    """What differs between a ``.partial``'s training record (``found``, as it stored it) and
    this training's ``record``, the first difference first, in words with both values; empty
    where ``found`` is no record (a ``.partial`` of a version that stored none)."""
    try:
        found = json.loads(found) if isinstance(found, str) else None
    except ValueError:
        found = None
    if not isinstance(found, dict) or not isinstance(found.get("settings"), dict):
        return []
    differ = [
        f"{name} {found['settings'].get(name)!r} there, {value!r} here"
        for name, value in record["settings"].items()
        if found["settings"].get(name) != value
    ]
    if found.get("city") != record["city"] or found.get("library") != record["library"]:
        differ.append(
            f"another library (key {found.get('library')!r} there, {record['library']!r} here)"
        )
    if found.get("more") != record["more"]:
        differ.append(
            f"other --more-library libraries ({len(found.get('more') or [])} there, "
            f"{len(record['more'])} here)"
        )
    if found.get("version") != record["version"] or found.get("format") != record["format"]:
        differ.append(f"gatetrace {found.get('version')} there, {record['version']} here")
    return differ


def _save_partial(
    path: Path, key: str, net, opt, sched, gen, epoch: int, losses, train_s,
    record: dict[str, Any],
) -> None:  # fmt: skip
    import torch

    buf = io.BytesIO()
    torch.save(
        {"key": key, "record": json.dumps(record, sort_keys=True), "net": _cpu_state(net),
         "opt": opt.state_dict(), "sched": sched.state_dict(), "gen": gen.get_state(),
         "epoch": epoch, "losses": torch.tensor(losses, dtype=torch.float64),
         "train_s": float(train_s)},
        buf,
    )  # fmt: skip
    _io.atomic_write_bytes(path, buf.getvalue())


def _load_partial(path: Path, key: str, record: dict[str, Any]) -> dict[str, Any]:
    """An unfinished training's state (read without pickles); another training's is refused,
    naming what differs (:func:`_record_differences`) where the file records it."""
    try:
        state = load_tensors(path)
        missing = [
            n for n in ("key", "net", "opt", "sched", "gen", "epoch", "losses", "train_s")
            if n not in state
        ]  # fmt: skip
        if missing:
            raise ValueError(f"it has no {', '.join(missing)}")
        found = state["key"]
    except Exception as exc:
        raise GatetraceError(
            f"cannot resume from {path}: {_reason(exc)}; remove it to start the training again"
        ) from None
    if found != key:
        # (it said "of other settings, another library or another gatetrace version", and
        # left the user to find which of some twenty)
        differ = _record_differences(state.get("record"), record)
        what = (
            f"of other settings: {', '.join(differ)}"
            if differ
            else "of other settings, another library or another gatetrace version"
        )
        raise GatetraceError(
            f"{path} holds an unfinished surrogate training {what}; remove it to start this "
            "one, or rerun those settings to resume it"
        )
    return state


def _along_wind_profile(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Mean along-wind velocity per level over the fluid nodes of samples ``x``, ``y``: the
    horizontally averaged wind profile inside the city (much slower than the inflow profile of
    open terrain in a dense canopy)."""
    nz1 = x.shape[1] - 2
    c = x[:, -2, 0, 0][:, None, None]
    s = x[:, -1, 0, 0][:, None, None]
    out = np.zeros(nz1, dtype=np.float32)
    for k in range(nz1):
        fluid = x[:, k] < 0.5
        along = y[:, k] * c + y[:, nz1 + k] * s
        out[k] = float(along[fluid].mean()) if fluid.any() else 0.0
    return out


def _evaluate(
    lib: FieldLibrary, train: list[int], hold: list[int], pred: np.ndarray | None,
    profile: np.ndarray | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Relative RMSE of the surrogate (``pred`` for ``hold``), of blending neighbours, and of
    the along-wind profile alone (``profile``, the surrogate's baseline, shaped as ``pred``)."""
    n, nz = lib.solid.shape[0], lib.solid.shape[2]
    flight = lib.z_levels() <= lib.ceiling_m + lib.dx
    mask = (lib.solid == 0) & flight[None, None, :]
    report: dict[str, Any] = {
        "held_out": [],
        "train_directions": [float(lib.angles_deg[d]) for d in train],
    }
    fields = _fields(pred, n, nz, lib.solid) if pred is not None else None
    prof = _fields(profile, n, nz, lib.solid) if profile is not None else None
    for r, d in enumerate(hold):
        true = lib.mean[d][:, mask]
        err = float(np.linalg.norm(fields[r][:, mask] - true) / np.linalg.norm(true))
        if prof is not None:
            report.setdefault("profile_rel_rmse", []).append(
                float(np.linalg.norm(prof[r][:, mask] - true) / np.linalg.norm(true))
            )
        if not train:  # another city's library: no field of it to blend
            report["held_out"].append(
                {"angle_deg": float(lib.angles_deg[d]), "surrogate_rel_rmse": err,
                 "blend_rel_rmse": None}
            )  # fmt: skip
            continue
        # the training directions on either side by angle (a library may list them unsorted)
        ahead = (lib.angles_deg[train] - lib.angles_deg[d]) % 360.0
        hi, lo = train[int(np.argmin(ahead))], train[int(np.argmax(ahead))]
        span = (lib.angles_deg[hi] - lib.angles_deg[lo]) % 360.0 or 360.0
        w = ((lib.angles_deg[d] - lib.angles_deg[lo]) % 360.0) / span
        blend = (1 - w) * lib.mean[lo][:, mask] + w * lib.mean[hi][:, mask]
        berr = float(np.linalg.norm(blend - true) / np.linalg.norm(true))
        report["held_out"].append(
            {"angle_deg": float(lib.angles_deg[d]), "surrogate_rel_rmse": err,
             "blend_rel_rmse": berr}
        )  # fmt: skip
    if hold:
        report["mean_surrogate_rel_rmse"] = float(
            np.mean([h["surrogate_rel_rmse"] for h in report["held_out"]])
        )
        if prof is not None:
            report["mean_profile_rel_rmse"] = float(np.mean(report["profile_rel_rmse"]))
        report["mean_blend_rel_rmse"] = (
            float(np.mean([h["blend_rel_rmse"] for h in report["held_out"]])) if train else None
        )
    solver_s = [s["wall_s"] for s in lib.meta.get("directions", []) if "wall_s" in s]
    report["solver_s_one_direction"] = float(np.mean(solver_s)) if solver_s else None
    return report


def evaluate_surrogate(model_path: str | Path, lib: FieldLibrary) -> dict[str, Any]:
    """Evaluate a saved surrogate on the directions of ``lib`` it was not trained on.

    For the library of the model's city: the directions not trained on, next to the blending
    of the library's fields at the training directions on either side. For the library of
    another city on the same lattice (a new site, none of whose fields the model saw, unless
    it was trained with it as ``more``): every direction, predicted on that city's buildings
    (``new_city`` in the report; no blending baseline, as no field of it is known).
    """
    blob = load_model(model_path)
    angles = lib.angles_deg
    shape, dx, digest = _lattice(lib, "the library")
    trained_dx = blob.get("meta", {}).get("dx")
    if isinstance(trained_dx, int | float):  # the model's own lattice, on either city
        _check_lattice((blob["solid"].shape, float(trained_dx)), (shape, dx),
                       f"the library evaluated with the surrogate {model_path}")  # fmt: skip
    new_city = digest != blob.get("city_digest")
    if new_city:
        seen = [m.get("city_digest") for m in blob["report"].get("more_libraries", [])]
        if digest in seen:
            raise GatetraceError(
                f"the surrogate {model_path} was trained on every direction of this city "
                "(as more training data): there is nothing held out to evaluate"
            )
        train, hold, solid = [], list(range(lib.num_directions)), lib.solid
    else:
        trained = np.asarray(blob["report"]["train_directions"], dtype=np.float64)
        train = [d for d in range(lib.num_directions) if np.any(np.isclose(angles[d], trained))]
        hold = [d for d in range(lib.num_directions) if d not in train]
        solid = None
        # (both said "the library holds no direction the surrogate was not trained on", also
        # of a library whose directions were all held out, but for one)
        was = ", ".join(f"{a:g}°" for a in trained)
        if not hold:
            raise GatetraceError(
                f"the library holds no direction the surrogate {model_path} was not trained on "
                f"(it was trained on {was}): evaluate it on a library of other directions of "
                "this city, or on one of another city of the same lattice"
            )
        if len(train) < 2:
            raise GatetraceError(
                f"the library holds {counted(len(train), 'direction')} of those the surrogate "
                f"{model_path} was trained on ({was}), and the blending it is compared with "
                "needs 2: evaluate it on a library of this city that holds them, as the one it "
                "was trained on"
            )
    t1 = time.perf_counter()
    predict_fields(model_path, angles[hold[:1]], solid)  # timed as a user would call it
    infer_s = time.perf_counter() - t1
    fields = _predict(blob, angles[hold], solid, model_path)
    depth = int(blob["config"]["depth"])
    pred = _targets(fields, depth)
    base = None
    if blob.get("profile") is not None:
        x = _inputs(lib.solid, np.radians(angles[hold]), depth)
        base = _baseline(x, blob["profile"])
    report = _evaluate(lib, train, hold, pred, base)
    report["inference_s_one_direction_incl_load"] = infer_s
    report["new_city"] = new_city
    return report


def predict_fields(
    model_path: str | Path, angles_deg: np.ndarray, solid: np.ndarray | None = None
) -> tuple[np.ndarray, dict[str, Any]]:
    """Fields ``[D, 3, n, n, nz]`` for ``angles_deg`` from a saved surrogate, and its blob.

    ``solid``: the building cells ``[n, n, nz]`` of another city on the same lattice (a
    library's ``solid``); default the city the model was trained for."""
    blob = load_model(model_path)
    fields = _predict(blob, angles_deg, solid, model_path)
    if solid is not None:
        blob["solid"] = np.asarray(solid, dtype=np.uint8)
    return fields, blob


def _predict(
    blob: dict[str, Any], angles_deg: np.ndarray, solid: np.ndarray | None, name: Any
) -> np.ndarray:
    """:func:`predict_fields` on a loaded model ``blob`` (``name``: its file, for errors)."""
    import torch

    if solid is None:
        solid = blob["solid"]
    elif solid.shape != blob["solid"].shape:
        raise GatetraceError(
            f"the surrogate {name} predicts on a lattice of {blob['solid'].shape} cells, not "
            f"{solid.shape}"
        )
    depth = int(blob["config"]["depth"])
    solid = np.asarray(solid, dtype=np.uint8)
    x = _inputs(solid, np.radians(np.asarray(angles_deg, dtype=np.float64)), depth)
    cfg = blob["config"]
    with torch.no_grad():
        pred = _net_outputs(blob["net"], x, cfg["modulated"], blob["profile"],
                            bool(cfg.get("canonical", False)), solid.shape[0])  # fmt: skip
    return _fields(pred, solid.shape[0], solid.shape[2], solid)


def _reason(exc: BaseException) -> str:
    """An exception's message on one line, or its type where it has none."""
    text = " ".join(str(exc).split())
    if len(text) > 300:
        text = text[:300] + " …"
    return text or type(exc).__name__


def load_tensors(path: str | Path) -> Any:
    """``torch.load(weights_only=True)`` on the CPU, with a one-line reason when it fails (torch's
    own message for a file it will not unpickle runs to several paragraphs, and a file cut
    short read as '[Errno 22] Invalid argument' or 'negative seek value')."""
    import pickle
    import zipfile

    import torch

    data = Path(path).read_bytes()
    if not zipfile.is_zipfile(io.BytesIO(data)):  # torch.save writes a zip archive
        raise ValueError("damaged or cut short (not the zip archive that torch.save writes)")
    try:
        return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except RuntimeError as exc:  # a zip archive of another kind (an .npz, say): torch's own
        # message is its C++ check ("[enforce fail at inline_container.cc:…] …")
        if "inline_container" not in str(exc) and "archive" not in str(exc):
            raise
        raise ValueError(
            "a zip archive, but not one that torch.save writes (an .npz or another zip file?)"
        ) from None
    except pickle.UnpicklingError:
        raise ValueError(
            "not a file of plain tensors and values (damaged, or holding other objects, which "
            "are never unpickled)"
        ) from None


#: What a saved surrogate's ``info`` must hold.
_MODEL_INFO = ("config", "in_ch", "out_ch", "profile", "city_digest", "meta", "report")


def load_model(path: str | Path) -> dict[str, Any]:
    """A saved surrogate as a dict (``state``, ``solid``, the ``info`` fields and ``net``, the
    network with its weights), read with ``torch.load(weights_only=True)``; a foreign or damaged
    file, or weights that do not fit this version's network, give one clear error."""
    if not Path(path).exists() or Path(path).is_dir():  # (it read "[Errno 2] No such file …")
        raise GatetraceError(
            f"wind surrogate {path} "
            + ("is a folder, not a file" if Path(path).is_dir() else "does not exist")
            + " (make one with `gatetrace wind train-surrogate`)"
        )
    try:
        blob = load_tensors(path)
        missing = [
            k for k in ("info", "state", "solid") if not isinstance(blob, dict) or k not in blob
        ]
        if missing:
            raise ValueError(f"not a surrogate model: no {', '.join(missing)} in it")
        info = json.loads(blob["info"])
        if not isinstance(info, dict):
            raise ValueError("its info is not a JSON object")
        if info.get("format") != MODEL_FORMAT:
            raise ValueError(f"format {info.get('format')!r}, expected {MODEL_FORMAT}")
        missing = [k for k in _MODEL_INFO if k not in info]
        if missing:
            raise ValueError(f"its info has no {', '.join(missing)}")
        out = {**info, "state": blob["state"], "solid": blob["solid"].numpy()}
    except Exception as exc:
        raise GatetraceError(
            f"cannot read the wind surrogate {path}: {_reason(exc)} "
            "(make it with `gatetrace wind train-surrogate`)"
        ) from None
    try:  # a model of another version's network (the format alone does not tell)
        cfg = out["config"]
        net = _net(int(out["in_ch"]), int(out["out_ch"]), int(cfg["width"]), int(cfg["depth"]),
                   bool(cfg.get("norm", False)))  # fmt: skip
        net.load_state_dict(out["state"])
    except Exception as exc:
        raise GatetraceError(
            f"cannot read the wind surrogate {path}: its weights do not fit the network of "
            f"gatetrace {__version__} (it was made by gatetrace "
            f"{out.get('package_version', '(unknown)')}: {_reason(exc)}); train it again with "
            "`gatetrace wind train-surrogate`"
        ) from None
    import torch

    if not all(bool(torch.isfinite(v).all()) for v in net.state_dict().values()):
        raise GatetraceError(  # every prediction would be NaN, every error in a report too
            f"the wind surrogate {path} holds NaN or infinite weights (its training diverged); "
            "train it again with `gatetrace wind train-surrogate` (a lower learning rate)"
        )
    out["net"] = net.eval()
    return out


def surrogate_library(
    city: Any, model_path: str | Path | None, num_directions: int = 24
) -> FieldLibrary:
    """A field library whose fields come from the surrogate (for the ``surrogate`` wind kind).

    ``model_path`` None: the surrogate shipped for a built-in city, if there is one.
    """
    if model_path is None:
        from importlib import resources

        shipped = Path(
            str(resources.files("gatetrace") / "data" / f"wind_surrogate_{city.name}.pt")
        )
        if not shipped.exists():
            raise GatetraceError(
                "the surrogate wind needs option 'model' (from `gatetrace wind train-surrogate`)"
            )
        model_path = shipped
    angles = np.arange(num_directions) * (360.0 / num_directions)
    blob = load_model(model_path)
    if blob.get("city_digest") != city.digest():  # before predicting every direction
        trained = blob.get("meta", {}).get("city_name")
        raise GatetraceError(
            f"wind surrogate {model_path} was trained for city {trained!r} (digest "
            f"{str(blob.get('city_digest'))[:12]}), not for {city.name!r} (digest "
            f"{city.digest()[:12]}); train one on this city's library with `gatetrace wind "
            "train-surrogate`"
        )
    fields = _predict(blob, angles, None, model_path)
    meta = dict(blob["meta"])
    meta["source"] = "surrogate"
    meta["directions"] = []
    lib = FieldLibrary(
        fields, np.zeros(fields[:, 0].shape, np.float32), np.asarray(blob["solid"]), angles, meta
    )
    problem = _inconsistency(lib)  # the checks a library file gets (the field wind reads it)
    if problem is not None:
        raise GatetraceError(
            f"the wind surrogate {model_path} gives no usable field library: {problem}; train "
            "it again with `gatetrace wind train-surrogate`"
        )
    return lib
