"""The paper's figures (Figs. 3–12), drawn with matplotlib's Agg renderer.

Each function draws one figure from data that the earlier stages wrote (training metrics, the
trace file, the analysis results and example arrays) and saves a PNG; none recomputes a
statistic, so the numbers printed on a figure are the numbers in the analysis tables. The
figures are plain :class:`matplotlib.figure.Figure` objects, not pyplot's: the user's backend
(a notebook's inline plots) and pyplot's open figures are left as they are.
"""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection, PatchCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon

from gatetrace._io import atomic_path
from gatetrace.analysis.alignment import format_p, znorm
from gatetrace.errors import GatetraceError
from gatetrace.trace.schema import Traces

__all__ = [
    "alignment_figure",
    "correlation_figure",
    "read_metrics",
    "share_figure",
    "training_curves",
    "trajectory_map",
    "uplift_figure",
]

DPI = 110
VARIANT_COLORS = {"ungated": "#4c72b0", "constrained": "#dd8452", "unconstrained": "#55a868"}


def _figure(figsize: tuple[float, float], nrows: int = 1, ncols: int = 1) -> tuple[Figure, Any]:
    """A figure and its axes, outside pyplot (nothing global to close; PNGs by Agg)."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols)


def _save(fig: Figure, path: str | os.PathLike[str]) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=DPI, format="png")
    return path


def _plain(text: str) -> str:
    """``text`` (a trace file's or training run's name, or a title holding one) as matplotlib draws
    it as written: its dollar signs escaped, since two of them read as mathtext (a trace file
    ``a$x$.parquet`` was labelled "a" and an italic x, ``b$\\foo$.parquet`` was a ValueError of
    the mathtext parser, with no report written)."""
    return text.replace("$", r"\$")


def _num(v: Any) -> float:
    if isinstance(v, (int, float)):
        return float(v)
    return math.nan


def read_metrics(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Read a training run's ``metrics.csv`` into ``{column: [rows] float array}``."""
    path = Path(path)
    if not path.is_file():
        raise GatetraceError(f"training metrics {path} do not exist")
    try:
        with path.open(newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            rows = list(reader)
            cols = reader.fieldnames or []
    except (UnicodeDecodeError, csv.Error) as exc:
        raise GatetraceError(f"training metrics {path} are not a CSV table ({exc})") from None
    for need in ("step", "Environment/Cumulative Reward", "Losses/Value Loss"):
        if need not in cols:
            raise GatetraceError(f"training metrics {path} lack the column {need!r}")
    if not rows:
        raise GatetraceError(f"training metrics {path} hold no rows")

    def conv(s: str) -> float:
        try:
            return float(s)
        except ValueError:
            return math.nan

    out = {c: np.array([conv(r.get(c) or "") for r in rows]) for c in cols}
    for need in ("step", "episodes"):
        if need in out and not np.all(np.isfinite(out[need])):
            raise GatetraceError(f"training metrics {path}: the {need!r} column has empty values")
    return out


def training_curves(
    metrics: dict[str, dict[str, np.ndarray]], column: str, ylabel: str, title: str, path: Path
) -> Path:
    """Figs. 3–4: ``column`` against training steps for each variant (raw and a moving average)."""
    fig, ax = _figure((7.5, 4.2))
    fig.subplots_adjust(left=0.1, right=0.97, bottom=0.13, top=0.91)
    for variant, m in metrics.items():
        x, y = m["step"], m[column]
        ok = np.isfinite(x) & np.isfinite(y)
        x, y = x[ok], y[ok]
        if x.size == 0:
            continue
        color = VARIANT_COLORS.get(variant)
        ax.plot(x, y, color=color, alpha=0.3, lw=0.8)
        w = max(1, x.size // 20)
        smooth = np.convolve(y, np.ones(w) / w, mode="valid") if x.size >= w else y
        label = _plain(f"{variant} ({w}-period mean)")
        ax.plot(x[w - 1 :], smooth, color=color, lw=1.8, label=label)
    ax.set_xlabel("training step (environment steps)")
    ax.set_ylabel(ylabel)
    ax.set_title(_plain(title))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def trajectory_map(traces: Traces, path: Path, title: str) -> tuple[Path, str]:
    """Fig. 5: the trajectories seen from above, over the buildings and wind when known.

    The background comes from the trace metadata when the rollout stored it (``extra["city"]``:
    the city's ``to_dict()``; ``extra["wind_map"]``: ``{"x": [nx], "y": [ny], "speed": [ny][nx],
    "z_m", "note"}``). Without it the map shows the paths alone, each coloured by the local wind
    speed the drone measured, which the trace always holds. Returns (path, what the map shows).
    """
    extra = traces.meta.extra or {}
    city = extra.get("city")
    wmap = extra.get("wind_map")
    fig, ax = _figure((7.4, 6.6))
    fig.subplots_adjust(left=0.11, right=0.93, bottom=0.08, top=0.9)
    shows = []
    if wmap:
        sp = np.asarray(wmap["speed"], dtype=float)
        # from 0 so that a uniform field shows as one honest colour, not a stretched scale
        top = max(float(np.nanmax(sp)), 1e-6)
        im = ax.pcolormesh(
            wmap["x"], wmap["y"], sp, cmap="viridis", shading="auto", zorder=0, vmin=0.0, vmax=top
        )
        fig.colorbar(im, ax=ax, fraction=0.04, pad=0.02, label="wind speed at map height (m/s)")
        shows.append(
            f"wind speed field ({wmap.get('note', 'at z = ' + str(wmap.get('z_m')) + ' m')})"
        )
    if city:
        ceiling = float(city.get("ceiling_m", np.inf))
        polys = [Polygon(np.asarray(b["exterior"]), closed=True) for b in city["buildings"]]
        faces = ["white" if float(b["height_m"]) >= ceiling else "0.75" for b in city["buildings"]]
        ax.add_collection(
            PatchCollection(polys, facecolor=faces, edgecolor="0.3", lw=0.5, zorder=1)
        )
        for tx, ty in city.get("towers", []):
            r = float(city.get("coverage_radius_m", 250.0))
            ax.add_patch(Circle((tx, ty), r, fill=False, ls="--", ec="tab:orange", lw=1, zorder=2))
            ax.plot(tx, ty, "^", color="tab:orange", ms=8, zorder=4)
        shows.append(
            "buildings (white: above the flight ceiling, grey: lower, can be overflown) and "
            f"signal towers with {city.get('coverage_radius_m', 250):g} m coverage (orange)"
        )
    speeds = np.linalg.norm(traces.wind_local, axis=1)
    finite = speeds[np.isfinite(speeds)]  # one infinite reading must not flatten the scale
    vmax = float(finite.max()) if finite.size else 1.0
    # a step without a reading (NaN, e.g. an env that gives no wind) is drawn grey: the colour
    # map leaves NaN transparent, which hid the whole path
    line_cmap = colormaps["magma"].with_extremes(bad="0.55") if not wmap else None
    for s in traces.slices().values():
        xy = traces.position[s, :2]
        if wmap:
            ax.plot(xy[:, 0], xy[:, 1], color="magenta", lw=1.2, alpha=0.85, zorder=3)
        else:
            seg = np.stack([xy[:-1], xy[1:]], axis=1)
            lc = LineCollection(seg, cmap=line_cmap, norm=Normalize(0, vmax), lw=1.6, zorder=3)
            lc.set_array(speeds[s][1:])
            ax.add_collection(lc)
        ax.plot(*xy[0], "o", color="tab:green", ms=5, zorder=5)
        ax.plot(
            *xy[-1],
            "x",
            color="tab:red" if traces.outcome[s.start] != "success" else "k",
            ms=6,
            zorder=5,
        )
    if not wmap and not finite.size:
        shows.append("paths in grey (the trace holds no wind readings)")
    elif not wmap:
        sm = ScalarMappable(cmap=line_cmap, norm=Normalize(0, vmax))
        fig.colorbar(
            sm, ax=ax, fraction=0.04, pad=0.02, label="local wind speed measured on the path (m/s)"
        )
        shows.append(
            "paths coloured by the local wind speed measured along them"
            + (" (grey: no reading)" if np.isnan(speeds).any() else "")
        )
    else:
        shows.append("paths (magenta)")
    if not city:
        shows.append("no building outlines (the trace holds no city)")
    if city:
        ax.set_xlim(0, float(city["size_m"]))
        ax.set_ylim(0, float(city["size_m"]))
    else:  # a square from the origin (or from the paths' low corner, where an env puts its
        # origin inside the area, e.g. at its centre) that holds every path
        xy = traces.position[:, :2]
        xy = xy[np.isfinite(xy).all(axis=1)]  # (a NaN or infinite limit is refused)
        lo, hi = (xy.min(axis=0), xy.max(axis=0)) if xy.size else (np.zeros(2), np.ones(2))
        lo = np.where(lo < 0.0, lo - 0.02 * float(np.max(hi - lo)), 0.0)
        span = max(float(np.max(hi - lo)) * 1.02, 1e-6)
        ax.set_xlim(lo[0], lo[0] + span)
        ax.set_ylim(lo[1], lo[1] + span)
    ax.set_aspect("equal")
    ax.set_xlabel("x, east (m)")
    ax.set_ylabel("y, north (m)")
    ax.set_title(f"{_plain(title)}\n○ start, × end (red × = not a success)", fontsize=10)
    return _save(fig, path), "; ".join(shows)


def _time_plot(
    t: np.ndarray,
    y: np.ndarray,
    names: tuple[str, ...],
    ylabel: str,
    title: str,
    path: Path,
    hline: float | None,
) -> Path:
    fig, ax = _figure((8, 4.8))
    fig.subplots_adjust(left=0.1, right=0.97, bottom=0.27, top=0.9)
    cmap = colormaps["tab10"]
    for k, name in enumerate(names):
        ax.plot(t, y[:, k], lw=1.2, color=cmap(k), label=name)
    if hline is not None:
        ax.axhline(hline, color="0.4", ls=":", lw=1)
    ax.set_xlabel("time in trajectory (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(_plain(title), fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(ncol=4, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.16))
    return _save(fig, path)


def share_figure(
    t: np.ndarray, shares_pct: np.ndarray, names: tuple[str, ...], title: str, path: Path
) -> Path:
    """Fig. 6: the share p_{t,k} × 100 of each category over one trajectory (1/K dotted)."""
    return _time_plot(
        t, shares_pct, names, "share of total gate mass p (%)", title, path, 100.0 / len(names)
    )


def uplift_figure(
    t: np.ndarray, uplift_pct: np.ndarray, names: tuple[str, ...], title: str, path: Path
) -> Path:
    """Fig. 7: the uplift (g − 0.5)/0.5 × 100 of each category over one trajectory (0 dotted)."""
    return _time_plot(t, uplift_pct, names, "uplift over the 0.5 baseline (%)", title, path, 0.0)


def _fmt(v: Any, digits: int = 3) -> str:
    if isinstance(v, (int, float)) and math.isfinite(v):
        return f"{v:.{digits}f}"
    if isinstance(v, dict) and "undefined" in v:
        return "undefined"
    return "n/a"


def _is(p_text: str) -> str:
    """``= 0.012`` for a printed p, or the bound itself (``≤ 2.2e-308``) for one that
    underflowed (:func:`~gatetrace.analysis.alignment.format_p`)."""
    return p_text if p_text.startswith("≤") else f"= {p_text}"


def correlation_figure(corr: dict[str, Any], title: str, path: Path) -> Path:
    """Fig. 8: Spearman matrices of raw and residualized gates, annotated with DI, PC1 and MAC."""
    names = corr["names"]
    fig, axes = _figure((13, 5.6), 1, 2)
    fig.subplots_adjust(left=0.08, right=0.88, bottom=0.2, top=0.86, wspace=0.35)
    # (the statistics of the gates that vary, where some are constant: say which)
    left = corr.get("left_out") or []
    without = f"\n(without constant {', '.join(left)})" if left else ""
    panels = (
        (
            "spearman",
            f"raw gates: MAC {_fmt(corr['mac'])}, DI {_fmt(corr['di'])}, PC1 ratio "
            f"{_fmt(corr['pc1_ratio'])}{without}",
        ),
        (
            "residual_spearman",
            f"common mode (PC1) removed: MAC {_fmt(corr['residual_mac'])}, DI "
            f"{_fmt(corr['residual_di'])}{without}",
        ),
    )
    for ax, (key, sub) in zip(axes, panels, strict=True):
        m = np.array([[np.nan if v is None else v for v in row] for row in corr[key]], dtype=float)
        im = ax.imshow(m, cmap="RdBu_r", vmin=-1, vmax=1)
        k = len(names)
        for i in range(k):
            for j in range(k):
                v = m[i, j]
                txt = "—" if not np.isfinite(v) else f"{v:.2f}"
                ax.text(
                    j,
                    i,
                    txt,
                    ha="center",
                    va="center",
                    fontsize=8,
                    color="white" if np.isfinite(v) and abs(v) > 0.6 else "black",
                )
        ax.set_xticks(range(k), names, rotation=45, ha="right")
        ax.set_yticks(range(k), names)
        ax.set_xlabel("gate j (category)")
        ax.set_ylabel("gate i (category)")
        ax.set_title(sub, fontsize=9)
    cax = fig.add_axes((0.9, 0.2, 0.015, 0.66))
    fig.colorbar(im, cax=cax, label="Spearman ρ (signed; — = undefined)")
    fig.suptitle(_plain(title), fontsize=11)
    return _save(fig, path)


def alignment_figure(
    ex: dict[str, np.ndarray],
    row: dict[str, Any],
    category: str,
    mode: str,
    dt_s: float,
    title: str,
    path: Path,
    cost: str = "abs",
    group_size: int = 1,
    delta_of: str = "vector",
    alpha: float | None = None,
) -> Path:
    """Figs. 9–12: four panels for one category and mode of the example trajectory.

    (A) the share (%, left axis) and the observation series (right axis) against time; the
    observation is the group's value (``group_size`` 1) or norm, or for ``mode="delta"`` the
    one-second delta ‖o_t − o_(t−n)‖ (written Δ1s; with ``delta_of="series"`` the change of the
    norm, |‖o_t‖ − ‖o_(t−n)‖|);
    (B) both z-normalized, with the DTW distance; (C) share against observation at matched steps
    with Spearman ρ and p (printed by :func:`format_p`, ``alpha`` one of its levels); (D) the
    local cost |z(p)_i − z(x)_j| (sampled to ≤ 300 × 300 cells) with the warping path and the
    diagonal.
    """
    from gatetrace.analysis.dtw import local_cost_matrix

    key = f"{category}/{mode}"
    p = np.asarray(ex[f"{key}/priority"], dtype=float)
    x = np.asarray(ex[f"{key}/observation"], dtype=float)
    steps = np.asarray(ex[f"{key}/steps"])
    pth = np.asarray(ex[f"{key}/path"])
    t = steps * dt_s
    o = f"o[{category}]" if group_size == 1 else f"‖o[{category}]‖ ({group_size} entries)"
    if mode == "delta":
        if group_size == 1:
            o = f"|Δ1s {category}|"
        elif delta_of == "series":  # the change of the norm, not the norm of the change
            o = f"|Δ1s ‖{category}‖| ({group_size} entries)"
        else:
            o = f"‖Δ1s {category}‖ ({group_size} entries)"
    obs_label = f"observation {o}"
    fig, axes = _figure((12, 8.6), 2, 2)
    a, b, c, d = axes.ravel()
    a.plot(t, p * 100, color="tab:blue", lw=1.1, label="priority share (%)")
    a.set_xlabel("time in trajectory (s)")
    a.set_ylabel("priority share p (%)", color="tab:blue")
    a2 = a.twinx()
    a2.plot(t, x, color="tab:red", lw=1.0, alpha=0.8, label=obs_label)
    a2.set_ylabel(obs_label, color="tab:red", fontsize=9)
    a.set_title("(A) priority and observation, before normalization", fontsize=10)
    zp, zx = znorm(p), znorm(x)  # (as the DTW of the analysis normalises them)
    b.plot(t, zp, color="tab:blue", lw=1.1, label="priority (z)")
    b.plot(t, zx, color="tab:red", lw=1.0, alpha=0.8, label="observation (z)")
    b.fill_between(t, zp, zx, color="0.6", alpha=0.25, lw=0, label="pointwise difference")
    b.set_xlabel("time in trajectory (s)")
    b.set_ylabel("z-score")
    b.legend(fontsize=8, loc="upper right")
    b.set_title(
        f"(B) z-normalized; DTW distance {_fmt(row['dtw'])} "
        f"({'mean |Δz|' if cost == 'abs' else 'RMS Δz'} along the path, L = {row['path_length']})",
        fontsize=9,
    )
    c.scatter(x, p * 100, s=5 if p.size > 500 else 16, alpha=0.5, color="tab:purple", lw=0)
    rho, pv = row["rho"], row["p"]
    pv_txt = format_p(pv, alpha)
    n_eff = row.get("n_eff")
    eff_txt = (
        f"\np* {_is(format_p(row.get('p_eff'), alpha))} (autocorrelation: N* = {n_eff:.1f})"
        + (f", q* {_is(format_p(row['q_eff'], alpha))} (all tests)"
           if isinstance(row.get("q_eff"), float) else "")
        if isinstance(n_eff, float) else ""
    )  # fmt: skip
    c.set_title(
        f"(C) matched steps: Spearman ρ = {_fmt(rho)}, p {_is(pv_txt)}, N = {row['n']}{eff_txt}",
        fontsize=9,
    )
    c.set_xlabel(obs_label, fontsize=8)
    c.set_ylabel("priority share p (%)")
    c.grid(alpha=0.3)
    cm, ii, jj = local_cost_matrix(zp, zx, cost=cost, max_size=300)
    im = d.imshow(
        cm,
        origin="lower",
        aspect="auto",
        cmap="Greys",
        extent=(jj[0] - 0.5, jj[-1] + 0.5, ii[0] - 0.5, ii[-1] + 0.5),
    )
    d.plot(pth[:, 1], pth[:, 0], color="tab:orange", lw=1.4, label="DTW warping path")
    n = max(p.size, x.size)
    d.plot([0, n - 1], [0, n - 1], color="tab:cyan", ls="--", lw=1, label="diagonal (no warping)")
    d.set_xlabel("observation index j (steps from series start)")
    d.set_ylabel("priority index i")
    d.legend(fontsize=8, loc="upper left")
    fig.colorbar(
        im,
        ax=d,
        fraction=0.045,
        pad=0.02,
        label="local cost |z(p)_i − z(x)_j|" if cost == "abs" else "local cost (z(p)_i − z(x)_j)²",
    )
    d.set_title("(D) DTW cost matrix and warping path", fontsize=10)
    fig.suptitle(_plain(title), fontsize=11)
    fig.subplots_adjust(left=0.07, right=0.93, bottom=0.07, top=0.92, wspace=0.3, hspace=0.3)
    return _save(fig, path)
