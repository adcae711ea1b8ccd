"""What the wind surrogate's baseline saves it from predicting (docs/wind.md, "Surrogate").

The surrogate (``gatetrace.wind.surrogate``) predicts the departure of the library's mean wind
from a baseline per level turned to the direction: by default the training fields' mean
along-wind profile. This prints, over the fluid nodes of every stored level (what the training
loss averages), the mean square of

- ``targets``: the fields themselves (a baseline of zero);
- ``− inflow``: their departure from the open-terrain inflow profile of the library's solver
  settings (``gatetrace.wind.solver.inflow_profile``, 1 at the reference height), turned to
  the direction;
- ``− along-wind``: their departure from the mean along-wind profile of the training samples
  (the module's own ``_along_wind_profile`` and ``_baseline``, what a model is trained on),

on the training directions with their 8 rotations and mirrors (as ``train_surrogate`` builds
them: every ``--holdout-every``-th direction, offset ``--holdout-offset``, left out) and on the
held-out directions; then both profiles per level in units of the reference speed. No
randomness: the same library gives the same tables.

Usage: ``python scripts/surrogate_baselines.py [--library FILE] [--holdout-every 4]
[--holdout-offset 1]`` (the shipped library by default; a few seconds).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from gatetrace.errors import GatetraceError
from gatetrace.wind import surrogate as S
from gatetrace.wind.library import FieldLibrary, shipped_library_path
from gatetrace.wind.solver import SolverConfig, inflow_profile

COLUMNS = ("directions", "samples", "targets", "− inflow", "− along-wind")
PROFILE_COLUMNS = ("z (m)", "inflow", "along-wind")


def _samples(lib: FieldLibrary, dirs: list[int], augment: bool, depth: int):
    """Base inputs and targets of ``dirs`` (with their 8 images where ``augment``)."""
    nz = lib.solid.shape[2]
    x_all = S._inputs(lib.solid, np.radians(lib.angles_deg), depth)
    y_all = S._targets(lib.mean, depth)
    pairs = [
        S._transform(x_all[d], y_all[d], k, flip, nz - 1)
        for d in dirs
        for flip in ((False, True) if augment else (False,))
        for k in range(4 if augment else 1)
    ]
    return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])


def _mean_square(x: np.ndarray, r: np.ndarray) -> float:
    """The mean of ``r`` ² over the fluid nodes of every level and component."""
    nz1 = x.shape[1] - 2
    fluid = np.tile(x[:, :nz1] < 0.5, (1, 3, 1, 1))
    return float(np.mean(r[fluid].astype(np.float64) ** 2))


def measure(lib: FieldLibrary, every: int, offset: int) -> tuple[list[list[str]], list[list[str]]]:
    cfg = S.SurrogateConfig(holdout_every=every, holdout_offset=offset)
    cfg.validate()
    n = lib.num_directions
    hold = [d for d in range(n) if every and d % every == offset % every]
    train = [d for d in range(n) if d not in hold]
    if len(train) < 2 or (every and not hold):
        raise GatetraceError(f"a library of {n} directions is too small to hold some out.")
    solver = SolverConfig(**lib.meta["solver"])
    z = lib.z_levels()[1:]
    inflow = inflow_profile(z, solver).astype(np.float32)
    x_tr, y_tr = _samples(lib, train, True, cfg.depth)
    along = S._along_wind_profile(x_tr, y_tr)
    rows = []
    for name, dirs, augment in (("training", train, True), ("held out", hold, False)):
        if not dirs:
            continue
        x, y = (x_tr, y_tr) if augment else _samples(lib, dirs, False, cfg.depth)
        ms = [_mean_square(x, y - S._baseline(x, p)) for p in (None, inflow, along)]
        rows.append([f"{name} ({len(dirs)})", str(len(x)), *(f"{v:.3f}" for v in ms)])
    profile = [
        [f"{h:.0f}", f"{a:.3f}", f"{b:.3f}"] for h, a, b in zip(z, inflow, along, strict=True)
    ]
    return rows, profile


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--library", default=None, help="library file (default: the shipped one)")
    ap.add_argument("--holdout-every", type=int, default=4, help="0: none held out")
    ap.add_argument("--holdout-offset", type=int, default=1)
    args = ap.parse_args(argv)
    try:
        lib = FieldLibrary.load(args.library or shipped_library_path("manhattan-seed0"))
        rows, profile = measure(lib, args.holdout_every, args.holdout_offset)
    except GatetraceError as exc:
        ap.error(str(exc))
    print(
        f"mean square over the fluid nodes of {lib.solid.shape[2] - 1} levels, "
        f"{lib.num_directions} directions (units of the reference speed)"
    )
    for cols, body in ((COLUMNS, rows), (PROFILE_COLUMNS, profile)):
        print("| " + " | ".join(cols) + " |")
        print("|" + "---|" * len(cols))
        for row in body:
            print("| " + " | ".join(row) + " |")
        print()
    sys.stdout.flush()


if __name__ == "__main__":
    main()
