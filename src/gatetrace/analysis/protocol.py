"""The paper's analysis protocol over one trace file (SPEC §8, paper §4.2, Table 3).

:func:`analyze_traces` runs, on a :class:`~gatetrace.trace.schema.Traces`:

1. share band and uplift statistics over all steps of all trajectories (:mod:`.stats`);
2. the gate correlation structure on raw gates, steps of all trajectories pooled
   (:mod:`.correlation`), and its summary statistics per trajectory with their mean and spread;
3. per trajectory and category, the alignment of the share with the observation series, raw and
   one-second delta (:mod:`.alignment`, :mod:`.dtw`): DTW distance and path length, Spearman ρ
   and p, and p* with the effective number of independent pairs N* (p allowing for the series'
   autocorrelation, :func:`~gatetrace.analysis.alignment.spearman_effective`);
4. aggregation over trajectories (Table 3): for each category and mode, mean and sample standard
   deviation (ddof = 1) of DTW and ρ over the trajectories where they are defined, the median p
   and the number of trajectories with p < α, and the same two of p*;
5. the delta change per category, over trajectories where both raw and delta are defined:
   ΔDTW % = (mean DTW_delta − mean DTW_raw) / mean DTW_raw × 100, Δρ = mean ρ_delta − mean ρ_raw,
   and the change of the association's strength Δ|ρ| = |mean ρ_delta| − |mean ρ_raw| and
   Δ|ρ| % = Δ|ρ| / |mean ρ_raw| × 100 (:func:`delta_change_row`; a signed Δρ / |ρ_raw| read
   "+70 %" for a negative ρ that weakened), undefined for |mean ρ_raw| < 0.1;
6. for one example trajectory, the series and DTW warping paths that the figures draw.

:func:`write_results` writes ``analysis.json``, CSV tables and ``examples.npz``;
:func:`load_results` reads them back for the report.
"""

from __future__ import annotations

import contextlib
import json
import numbers
import os
import zipfile
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numba as nb
import numpy as np

from gatetrace import __version__
from gatetrace._io import (
    atomic_path,
    atomic_write_text,
    changed_files,
    check_writable_file,
    csv_text,
    damaged_products,
    file_digests,
    output_lock,
)
from gatetrace._jsoncheck import (
    BadEntry,
    entries,
    is_count,
    is_int,
    is_num,
    is_stat,
    short_repr,
    table,
)
from gatetrace.analysis.alignment import (
    DELTA_OF,
    FDR_METHODS,
    MAX_TREND_DEGREE,
    add_q_values,
    pair_series,
    spearman_with_net_of_time,
    stouffer_signed,
    znorm,
)
from gatetrace.analysis.correlation import correlation_structure, gates_text
from gatetrace.analysis.dtw import dtw, dtw_batch, path_workers
from gatetrace.analysis.stats import band_stats, uplift, uplift_cv_note
from gatetrace.analysis.undefined import Stat, Undefined, csv_cell, is_defined, to_json_value
from gatetrace.errors import GatetraceError, check_kind, counted
from gatetrace.trace.schema import Traces, check_traces

__all__ = [
    "ABS_RHO_PCT_MIN",
    "DELTA_CHANGE_KEYS",
    "MODES",
    "RESULTS_VERSION",
    "AnalysisConfig",
    "AnalysisResults",
    "analyze_file",
    "analyze_traces",
    "current_results",
    "delta_change_row",
    "left_out_note",
    "load_results",
    "sign_change_note",
    "write_results",
]

MODES = ("raw", "delta")

#: Why a grouping of one group has no alignment: its share is g / (g + ε), 1 but for the last
#: digits, which carry the gate's changes only as rounding (a z-normalised DTW and a rank
#: correlation of them are of that rounding), and a priority among one group is none.
ONE_GROUP = Undefined(
    "the grouping has one group, whose share g / (g + ε) is 1 but for rounding: it ranks no "
    "priority"
)
#: The version of the results' definitions, recorded in ``analysis.json``; an analysis kept
#: with another (or none) is redone by the report (:func:`results_are_of`). 2: Table 6's
#: Δ|ρ| and Δ|ρ| % (the change of |ρ|), replacing a Δρ % signed against |ρ_raw|; 3:
#: Spearman's p exact by permutation for a few samples (p = 0 at |ρ| = 1 with N = 3 before);
#: 4: the autocorrelation-adjusted p* and N* of every alignment, and Table 5's median p* and
#: count of p* < α; 5: the q* of every alignment (p* corrected for the analysis' many tests,
#: :attr:`AnalysisConfig.fdr`) and Table 5's count of q* < α; 6: per category and mode the
#: trajectories' p* pooled (Stouffer's signed z) with its own q; 7: every alignment's ρ net
#: of time (the partial rank correlation given the step) and its mean per category and mode;
#: 8: the p* of every ρ net of time, pooled per category and mode with its own q; 9: no p
#: below P_FLOOR (one that underflowed to 0.0 is that bound), MAC, DI, the PC1 ratio and the
#: residualized structure of the gates that vary where some are constant (``left_out``), and
#: Table 6's Δ|ρ| % undefined for a |mean ρ_raw| below ABS_RHO_PCT_MIN, and the p at |ρ| = 1
#: of ties that are not symmetric half what it was (one sign only can be perfect); 10: p* = p
#: where N* = N (for a few samples with ties it was the t p that the exact p replaces).
RESULTS_VERSION = 10
#: The files :func:`write_results` writes into a results folder.
RESULT_FILES = (
    "analysis.json", "share_stats.csv", "uplift_stats.csv", "correlation_spearman.csv",
    "correlation_residual.csv", "cair.csv", "correlation_summary.csv",
    "correlation_per_trajectory.csv", "alignment.csv", "table3.csv", "delta_change.csv",
    "examples.npz",
)  # fmt: skip
_CORR_KEYS = ("mac", "di", "pc1_ratio", "residual_mac", "residual_di")
#: Columns of the raw → delta change table, per category.
DELTA_CHANGE_KEYS = (
    "n",
    "dtw_raw",
    "dtw_delta",
    "dtw_change_pct",
    "rho_raw",
    "rho_delta",
    "rho_change",
    "abs_rho_change",
    "abs_rho_change_pct",
)


#: Below this |mean ρ_raw|, Table 6's Δ|ρ| % is undefined: a share of so weak an association
#: (+0.001 → +0.155 read +15,400 %) measures how near ρ_raw is to 0, not a change of strength.
ABS_RHO_PCT_MIN = 0.1


def delta_change_row(
    n: int, dtw_raw: float, dtw_delta: float, rho_raw: float, rho_delta: float
) -> dict[str, Any]:
    """One category's raw → delta change from the means over its ``n`` trajectories.

    ΔDTW % = (DTW_delta − DTW_raw) / DTW_raw × 100; Δρ = ρ_delta − ρ_raw (signed);
    Δ|ρ| = |ρ_delta| − |ρ_raw|, the change of the association's strength whatever its sign,
    and Δ|ρ| % = Δ|ρ| / |ρ_raw| × 100: ρ −0.5 → −0.15 is Δρ +0.35 but Δ|ρ| −70 % (weaker).
    A zero DTW_raw, and a |ρ_raw| below :data:`ABS_RHO_PCT_MIN`, give :class:`Undefined`.
    """
    ar = abs(rho_raw)
    pct: Stat = (
        (abs(rho_delta) - ar) / ar * 100.0
        if ar >= ABS_RHO_PCT_MIN
        else Undefined(
            f"|mean ρ raw| {ar:.6g} is below {ABS_RHO_PCT_MIN}: a % of so weak an "
            "association is not a change of strength (Δ|ρ| gives it)"
        )
    )
    return {
        "n": n, "dtw_raw": dtw_raw, "dtw_delta": dtw_delta,
        "dtw_change_pct": (
            (dtw_delta - dtw_raw) / dtw_raw * 100.0 if dtw_raw > 0 else Undefined("raw DTW is 0")
        ),
        "rho_raw": rho_raw, "rho_delta": rho_delta, "rho_change": rho_delta - rho_raw,
        "abs_rho_change": abs(rho_delta) - ar,
        "abs_rho_change_pct": pct,
    }  # fmt: skip


def left_out_note(gates: Any) -> str:
    """The note of a correlation statistic computed without the constant ``gates``
    (:attr:`~gatetrace.analysis.correlation.CorrelationStructure.left_out`), else ""."""
    if not gates:
        return ""
    return f"without {gates_text(list(gates))} (constant over all steps)"


def sign_change_note(row: dict[str, Any]) -> str:
    """The note of a delta-change row whose mean ρ has opposite signs raw and delta (its Δ|ρ|
    compares the strengths of associations of opposite directions), else ""."""
    rr, rd = row.get("rho_raw"), row.get("rho_delta")
    if isinstance(rr, float) and isinstance(rd, float) and rr * rd < 0:
        return f"ρ changes sign ({rr:+.3f} raw, {rd:+.3f} delta)"
    return ""


@dataclass(frozen=True)
class AnalysisConfig:
    """Settings of the analysis protocol."""

    window: int | None = None
    """Sakoe–Chiba radius r in steps (|i − j| ≤ r); None: no window (the paper's setting)."""
    cost: str = "abs"
    """DTW local cost: "abs" |a − b| (default) or "sq" (a − b)²."""
    delta_categories: tuple[str, ...] | None = None
    """Categories that get the one-second delta analysis; None: all (the paper: wind, distance)."""
    example_trajectory: int | None = None
    """Trajectory drawn in alignment figures; None: the first successful one, else the first."""
    alpha: float = 0.05
    """Significance level for counting trajectories with p < α."""
    delta_of: str = "vector"
    """The one-second delta of a vector group: "vector" ‖o_t − o_{t−n}‖ (the norm of the change)
    or "series" |x_t − x_{t−n}| of its reduced series x (the change of the norm; SPEC §8's
    formula read on the alignment series). The same for 1-D groups."""
    fdr: str = "bh"
    """How the autocorrelation-adjusted p* of all an analysis' alignments (every trajectory,
    category and mode) are corrected for testing many at once: "bh" Benjamini–Hochberg (the
    false discovery rate at α under independence or positive dependence of the tests) or "by"
    Benjamini–Yekutieli (under any dependence; more conservative)."""
    trend_degree: int = 1
    """The trend in time that ρ net of time (and its p*) takes out of each series: 1 a line in
    the rank of time (the partial rank correlation given the step), 2 … 5 a polynomial of that
    degree in it, which also takes out a trend that rises and falls."""

    def __post_init__(self) -> None:
        if self.window is not None and (
            not isinstance(self.window, numbers.Integral)
            or isinstance(self.window, bool)
            or not 0 <= self.window <= 10**9
        ):
            raise GatetraceError(
                f"the DTW window must be in [0, 10⁹] steps (a whole number) or none, "
                f"got {self.window!r}"
            )
        if self.cost not in ("abs", "sq"):
            raise GatetraceError(f"the DTW local cost must be 'abs' or 'sq', got {self.cost!r}")
        a = self.alpha
        if not (isinstance(a, numbers.Real) and not isinstance(a, bool) and 0.0 < a < 1.0):
            raise GatetraceError(f"alpha must be a number in (0, 1), got {a!r}")
        cats = self.delta_categories
        if cats is not None and (
            isinstance(cats, (str, bytes))
            or not isinstance(cats, (list, tuple))
            or not all(isinstance(c, str) for c in cats)
        ):  # (a string would be taken letter by letter)
            raise GatetraceError(
                f"the delta categories must be a list of group names or none, got {cats!r}"
            )
        twice = next((c for i, c in enumerate(cats or ()) if c in cats[:i]), None)
        if twice is not None:  # (one row of it, and the results' settings named it twice)
            raise GatetraceError(
                f"the delta categories name {twice!r} twice ({', '.join(cats)}); give each once"
            )
        ex = self.example_trajectory
        if ex is not None and (not isinstance(ex, numbers.Integral) or isinstance(ex, bool)):
            raise GatetraceError(
                f"the example trajectory must be a whole number or none (a trajectory id), "
                f"got {ex!r}"
            )
        if self.delta_of not in DELTA_OF:
            raise GatetraceError(  # (it named the Python field alone, for --delta-of too)
                "the delta form (delta_of, --delta-of) must be 'vector' or 'series', got "
                f"{self.delta_of!r}"
            )
        d = self.trend_degree
        if not (isinstance(d, numbers.Integral) and not isinstance(d, bool)) or not (
            1 <= d <= MAX_TREND_DEGREE
        ):
            raise GatetraceError(
                f"the trend degree must be a whole number in [1, {MAX_TREND_DEGREE}], got {d!r}"
            )
        if self.fdr not in FDR_METHODS:
            raise GatetraceError(
                f"the false-discovery-rate method must be 'bh' (Benjamini–Hochberg) or 'by' "
                f"(Benjamini–Yekutieli), got {self.fdr!r}"
            )


@dataclass
class AnalysisResults:
    """Everything the protocol computed; ``to_dict`` is the JSON form, ``examples`` the arrays."""

    meta: dict[str, Any]
    share_stats: dict[str, dict[str, Stat]]
    uplift_stats: dict[str, dict[str, Stat]]
    correlation: dict[str, Any]
    alignment: list[dict[str, Any]]
    summary: dict[str, dict[str, dict[str, Any]]]
    delta_change: dict[str, dict[str, Any]]
    examples: dict[str, np.ndarray] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return to_json_value(
            {
                "meta": self.meta,
                "share_stats_pct": self.share_stats,
                "uplift_stats_pct": self.uplift_stats,
                "correlation": self.correlation,
                "alignment": self.alignment,
                "summary": self.summary,
                "delta_change": self.delta_change,
            }
        )


def _mean_std(values: list[float], what: str) -> tuple[Stat, Stat]:
    if not values:
        u = Undefined(f"{what} is undefined on every trajectory")
        return u, u
    mean = float(np.mean(values))
    if len(values) < 2:
        return mean, Undefined("a spread needs at least 2 trajectories with a defined value")
    return mean, float(np.std(values, ddof=1))


def _mean_of(values: list[Stat], what: str) -> Stat:
    """The mean of the defined ones among ``values``, else why none is (the first reason)."""
    got = [v for v in values if isinstance(v, float)]
    if got:
        return float(np.mean(got))
    first = next((v for v in values if isinstance(v, Undefined)), None)
    return Undefined(
        f"{what} is undefined on every trajectory" + (f" ({first.reason})" if first else "")
    )


def _named_series(v: Stat, group: str) -> Stat:
    """An undefined statistic of a share and an observation with its series named."""
    if isinstance(v, Undefined):
        return Undefined(
            v.reason.replace("first series", f"share of {group!r}").replace(
                "second series", f"observation of {group!r}"
            )
        )
    return v


def _joined(row: dict[str, Any]) -> str:
    """A Table 3 row's notes as one CSV cell."""
    return " | ".join(row["notes"])


def _reasons(rows: list[dict[str, Any]]) -> list[str]:
    c = Counter(r["undefined"] for r in rows if r["undefined"])
    return [f"{counted(n, 'trajectory', 'trajectories')}: {why}" for why, n in c.most_common()]


def _own_reasons(values: tuple[Any, ...]) -> list[str]:
    """The distinct reasons of the undefined ones among a row's own statistics (a spread over
    one trajectory, …), after the trajectories' reasons."""
    out: list[str] = []
    for v in values:
        if isinstance(v, Undefined) and v.reason not in out:
            out.append(v.reason)
    return out


def analyze_traces(traces: Traces, config: AnalysisConfig | None = None) -> AnalysisResults:
    """Run the whole protocol on ``traces``; see the module docstring for each step."""
    check_kind(
        traces, Traces, "the traces to analyse", "read_traces(path); analyze_file takes a path"
    )
    check_kind(config, (AnalysisConfig, type(None)), "the analysis config")
    cfg = config or AnalysisConfig()
    # (a NaN gate passed as "gated" and left every pooled statistic undefined; rows out of
    # order mixed the trajectories; observations narrower than the groups were sliced short
    # without a word: a trace file refuses all of these when read, traces made in memory here)
    check_traces(traces, "traces")
    groups = traces.meta.groups
    names = groups.names
    lag = traces.meta.steps_per_second
    delta_cats = names if cfg.delta_categories is None else tuple(cfg.delta_categories)
    bad = [c for c in delta_cats if c not in names]
    if bad:
        raise GatetraceError(f"delta categories {bad} are not observation groups {list(names)}")
    slices = traces.slices()
    outcomes = traces.outcomes()
    tids = list(slices)
    if cfg.example_trajectory is None:
        ok = [t for t in tids if outcomes[t] == "success"]
        example = ok[0] if ok else tids[0]
    elif cfg.example_trajectory in slices:
        example = cfg.example_trajectory
    else:
        # (of hundreds of trajectories, it listed every id)
        shown = ", ".join(map(str, tids[:10])) + (
            f", … ({len(tids)} in all)" if len(tids) > 10 else ""
        )
        raise GatetraceError(
            f"example trajectory {cfg.example_trajectory} is not in the traces [{shown}]"
        )

    # 3. alignment pairs of every trajectory, category and mode
    rows: list[dict[str, Any]] = []
    pairs: list[tuple[int, Any]] = []  # (row index, PairSeries) of defined, non-example pairs
    ex_pairs: list[tuple[int, Any]] = []
    for tid, s in slices.items():
        for k, grp in enumerate(groups):
            for mode in MODES:
                if mode == "delta" and grp.name not in delta_cats:
                    continue
                ps = pair_series(
                    traces.shares[s, k],
                    traces.obs[s, grp.slice],
                    mode=mode,
                    lag=lag,
                    category=grp.name,
                    delta_of=cfg.delta_of,
                )
                if len(groups) == 1 and ps.undefined is None:
                    ps = replace(ps, undefined=ONE_GROUP)
                row: dict[str, Any] = {
                    "trajectory": tid, "category": grp.name, "mode": mode,
                    "n": int(ps.priority.size), "dtw": None, "path_length": None,
                    "rho": None, "p": None, "n_eff": None, "p_eff": None, "rho_net_time": None,
                    "p_net_time": None,
                    "undefined": ps.undefined.reason if ps.undefined else "",
                }  # fmt: skip
                rows.append(row)
                if ps.undefined is None:
                    stats = spearman_with_net_of_time(
                        ps.priority, ps.observation, ps.steps, cfg.trend_degree
                    )
                    row["rho"], row["p"], row["n_eff"], row["p_eff"] = stats[:4]
                    row["rho_net_time"], row["p_net_time"] = (
                        _named_series(v, grp.name) for v in stats[4:]
                    )
                    (ex_pairs if tid == example else pairs).append((len(rows) - 1, ps))

    # the example's warping paths, computed below on as many threads as their bands fit in
    # memory, a path that cannot fit alone refused before any other work (a long flight
    # without a window)
    sizes = [(ps.priority.size, ps.observation.size) for _, ps in ex_pairs]
    workers = path_workers(sizes, cfg.window, max(1, nb.get_num_threads()))
    d, length = dtw_batch(
        [(znorm(ps.priority), znorm(ps.observation)) for _, ps in pairs],
        window=cfg.window,
        cost=cfg.cost,
    )
    for (ri, _), dv, lv in zip(pairs, d, length, strict=True):
        rows[ri]["dtw"], rows[ri]["path_length"] = float(dv), int(lv)

    examples: dict[str, np.ndarray] = {"trajectory": np.array([example])}

    def one(item: tuple[int, Any]) -> tuple[int, Any]:
        ri, ps = item
        return ri, dtw(znorm(ps.priority), znorm(ps.observation), window=cfg.window, cost=cfg.cost)

    with ThreadPoolExecutor(max_workers=workers) as pool:
        for ri, res in pool.map(one, ex_pairs):
            row = rows[ri]
            row["dtw"], row["path_length"] = res.distance, res.path_length
            ps = dict(ex_pairs)[ri]
            key = f"{row['category']}/{row['mode']}"
            examples[f"{key}/priority"] = ps.priority
            examples[f"{key}/observation"] = ps.observation
            examples[f"{key}/steps"] = ps.steps
            examples[f"{key}/path"] = res.path
    for row in rows:
        if row["undefined"]:
            reason = Undefined(row["undefined"])
            row["dtw"] = row["rho"] = row["p"] = row["n_eff"] = row["p_eff"] = reason
            row["rho_net_time"] = row["p_net_time"] = reason
    # the p* of every alignment of the analysis (all trajectories, categories and modes) as one
    # family, corrected for testing them all; where p* is undefined, so is q*, for that reason
    family = add_q_values(rows, "p_eff", "q_eff", cfg.fdr)

    # 4. Table 3
    summary: dict[str, dict[str, dict[str, Any]]] = {m: {} for m in MODES}
    for mode in MODES:
        for name in names:
            sel = [r for r in rows if r["mode"] == mode and r["category"] == name]
            if not sel:
                continue
            good = [r for r in sel if not r["undefined"]]
            dm, ds = _mean_std([r["dtw"] for r in good], f"DTW of {name} ({mode})")
            rm, rs = _mean_std([r["rho"] for r in good], f"Spearman ρ of {name} ({mode})")
            adjusted = [r["p_eff"] for r in good if not isinstance(r["p_eff"], Undefined)]
            few = len(good) - len(adjusted)  # (N* ≤ 2: the reason names each one's N*)
            few_note = (
                [f"{counted(few, 'trajectory', 'trajectories')}: p* undefined, the series' "
                 "autocorrelation leaves 2 or fewer effective independent pairs"]
                if few else []
            )  # fmt: skip
            pooled = [r for r in good if isinstance(r["p_eff"], float)]
            z_pool, p_pool = stouffer_signed(
                [r["rho"] for r in pooled], [r["p_eff"] for r in pooled]
            )
            pooled_net = [r for r in good if isinstance(r["p_net_time"], float)]
            # the trajectories the test net of time leaves out (a series on the trend, N* too
            # small), so that its mean and pooled p say over how many they are
            why_net = Counter(
                r["rho_net_time"].reason
                if isinstance(r["rho_net_time"], Undefined)
                else "the residuals' autocorrelation leaves too few effective independent pairs"
                for r in good
                if not isinstance(r["p_net_time"], float)
            )
            net_note = [
                f"{counted(n, 'trajectory', 'trajectories')}: p* net of time undefined ({why})"
                for why, n in why_net.most_common()
            ]
            z_net, p_net = stouffer_signed(
                [r["rho_net_time"] for r in pooled_net],
                [r["p_net_time"] for r in pooled_net],
                what=f"p net of time of {name} ({mode})",
            )
            no_adjusted = rm if not good else Undefined(
                f"no trajectory has an autocorrelation-adjusted p* of {name} ({mode})"
            )  # fmt: skip
            summary[mode][name] = {
                "dtw_mean": dm, "dtw_std": ds, "rho_mean": rm, "rho_std": rs,
                "p_median": float(np.median([r["p"] for r in good])) if good else rm,
                "n_significant": sum(1 for r in good if r["p"] < cfg.alpha),
                "p_eff_median": float(np.median(adjusted)) if adjusted else no_adjusted,
                "n_significant_eff": sum(1 for p in adjusted if p < cfg.alpha),
                "n_discoveries_eff": sum(
                    1 for r in good if is_defined(r["q_eff"]) and r["q_eff"] < cfg.alpha
                ),
                "rho_net_time_mean": _mean_of(
                    [r["rho_net_time"] for r in good], f"ρ net of time of {name} ({mode})"
                ) if good else rm,
                "z_pooled": z_pool if good else rm,
                "p_pooled": p_pool if good else rm,
                "z_pooled_net_time": z_net if good else rm,
                "p_pooled_net_time": p_net if good else rm,
                "n_defined_eff": len(adjusted),
                "n_defined": len(good), "n_trajectories": len(sel),
                "notes": _reasons(sel) + few_note + net_note + _own_reasons((dm, ds, rm, rs)),
            }  # fmt: skip

    # the pooled tests of every category and mode as one family, corrected as the rows are
    cells = [x for cats in summary.values() for x in cats.values()]
    add_q_values(cells, "p_pooled", "q_pooled", cfg.fdr)
    add_q_values(cells, "p_pooled_net_time", "q_pooled_net_time", cfg.fdr)

    # 5. delta change, on trajectories where both modes are defined
    delta_change: dict[str, dict[str, Any]] = {}
    for name in delta_cats:
        by = {(r["trajectory"], r["mode"]): r for r in rows if r["category"] == name}
        both = [
            t for t in tids if not by[(t, "raw")]["undefined"] and not by[(t, "delta")]["undefined"]
        ]
        if not both:
            u = Undefined(f"no trajectory has both raw and delta alignment of {name} defined")
            delta_change[name] = dict.fromkeys(
                DELTA_CHANGE_KEYS,
                u,
            )
            delta_change[name]["n"] = 0
            continue
        dr = float(np.mean([by[(t, "raw")]["dtw"] for t in both]))
        dd = float(np.mean([by[(t, "delta")]["dtw"] for t in both]))
        rr = float(np.mean([by[(t, "raw")]["rho"] for t in both]))
        rd = float(np.mean([by[(t, "delta")]["rho"] for t in both]))
        delta_change[name] = delta_change_row(len(both), dr, dd, rr, rd)

    # 1–2. statistics on all steps pooled
    # (in double precision: the float32 shares times 100 were rounded to float32 again)
    share_stats = band_stats(np.asarray(traces.shares, dtype=np.float64) * 100.0, names)
    uplift_stats = band_stats(uplift(traces.gates), names)
    corr = correlation_structure(traces.gates, names).to_dict()
    # the same summary statistics on each trajectory alone, and their spread
    per_traj = {}
    # (the trajectories whose statistics leave out constant gates, per statistic)
    left_out: dict[str, Counter[str]] = {k: Counter() for k in _CORR_KEYS}
    for tid, s in slices.items():
        cs = correlation_structure(traces.gates[s], names)
        per_traj[str(tid)] = {k: getattr(cs, k) for k in _CORR_KEYS}
        if cs.left_out and any(is_defined(getattr(cs, k)) for k in _CORR_KEYS):
            per_traj[str(tid)]["left_out"] = list(cs.left_out)
        for k in _CORR_KEYS:
            if cs.left_out and is_defined(getattr(cs, k)):
                left_out[k][left_out_note(cs.left_out)] += 1
    corr["per_trajectory"] = per_traj
    corr["per_trajectory_summary"] = {}
    for k in _CORR_KEYS:
        vals = [v[k] for v in per_traj.values() if is_defined(v[k])]
        m, sd = _mean_std(vals, k)
        # the undefined trajectories' reasons, then those of the mean or spread (as Table 3)
        why = Counter(v[k].reason for v in per_traj.values() if not is_defined(v[k]))
        why.update(left_out[k])
        notes = [f"{counted(n, 'trajectory', 'trajectories')}: {r}" for r, n in why.most_common()]
        corr["per_trajectory_summary"][k] = {
            "mean": m, "std": sd, "n_defined": len(vals), "notes": notes + _own_reasons((m, sd)),
        }  # fmt: skip

    meta = {
        "package_version": __version__,
        "results_version": RESULTS_VERSION,
        "trace": traces.meta.to_dict(),
        "config": asdict(cfg),
        "n_trajectories": len(tids),
        "steps": {str(t): s.stop - s.start for t, s in slices.items()},
        "outcomes": {str(t): o for t, o in outcomes.items()},
        "example_trajectory": example,
        "delta_lag_steps": lag,
        "fdr_family_size": family,
        "dtw_definition": (
            f"local cost {'|a−b|' if cfg.cost == 'abs' else '(a−b)²'} on z-normalized series, "
            "symmetric1 steps, divided by the warping path length"
            + (" (then square root)" if cfg.cost == "sq" else "")
            + (
                f", Sakoe–Chiba radius {cfg.window} steps"
                if cfg.window is not None
                else ", no window"
            )
        ),
    }
    return AnalysisResults(
        meta, share_stats, uplift_stats, corr, rows, summary, delta_change, examples
    )


def _csv(header: list[str], rows: list[list[Any]]) -> str:
    # (every float read back is the number computed; the JSON holds the same)
    return csv_text(header, rows, csv_cell)


def _note(values: list[Any]) -> str:
    return "; ".join(sorted({v.reason for v in values if isinstance(v, Undefined)}))


def write_results(
    results: AnalysisResults,
    out_dir: str | os.PathLike[str],
    trace_sha256: str | None = None,
    *,
    _locked: bool = False,
) -> list[Path]:
    """Write the CSV tables, ``examples.npz`` and then ``analysis.json`` into ``out_dir``.

    Each file is written atomically, and ``analysis.json``, which marks a finished analysis,
    is removed first and written last (recording the SHA-256 of the others, ``meta.files``),
    so an interrupted write never looks finished, nor one of its files deleted or changed
    since. All are written holding the lock of ``analysis.json``
    (:func:`gatetrace._io.output_lock`, a hidden
    file in ``out_dir``): two writers of one folder at once (two ``analyze`` or ``report``
    runs) write it one after the other, so its files are all of one of them, never the tables
    of one beside the other's marker.
    ``trace_sha256``: the SHA-256 of the trace file analysed, recorded in the metadata (so
    that a changed trace file is noticed, :func:`results_are_of`).
    """
    check_kind(results, AnalysisResults, "the results to write", "analyze_traces makes them")
    out = Path(out_dir)
    marker = out / "analysis.json"
    for name in RESULT_FILES:  # every target first: a folder in the way writes nothing
        check_writable_file(out / name)
    texts: dict[str, str] = {}
    data = results.to_dict()
    if trace_sha256 is not None:
        data["meta"] = {**data["meta"], "trace_sha256": trace_sha256}
    # insertion order kept: categories stay in observation-group order
    keys = ["mean", "std", "cv_pct", "min", "max", "range"]
    for fname, st, more in (
        ("share_stats.csv", results.share_stats, lambda v: ""),
        ("uplift_stats.csv", results.uplift_stats, uplift_cv_note),
    ):
        texts[fname] = _csv(
            ["category", *keys, "note"],
            [
                [
                    c,
                    *[v[k] for k in keys],
                    "; ".join(n for n in (_note(list(v.values())), more(v)) if n),
                ]
                for c, v in st.items()
            ],
        )
    corr = results.correlation
    names = corr["names"]
    for fname, key in (
        ("correlation_spearman.csv", "spearman"),
        ("correlation_residual.csv", "residual_spearman"),
        ("cair.csv", "cair"),
    ):
        texts[fname] = _csv(
            ["category", *names], [[n, *row] for n, row in zip(names, corr[key], strict=True)]
        )
    texts["correlation_summary.csv"] = _csv(
        ["statistic", "value", "note"],
        [[k, corr[k], corr[k].reason if isinstance(corr[k], Undefined)
          else left_out_note(corr.get("left_out", ()))]
         for k in ("mac", "di", "pc1_ratio", "residual_mac", "residual_di")],
    )  # fmt: skip
    texts["correlation_per_trajectory.csv"] = _csv(
        ["trajectory", *_CORR_KEYS, "note"],
        [
            [
                t,
                *[v[k] for k in _CORR_KEYS],
                "; ".join(
                    n for n in (_note(list(v.values())), left_out_note(v.get("left_out"))) if n
                ),
            ]
            for t, v in corr["per_trajectory"].items()
        ],
    )
    cols = ["trajectory", "category", "mode", "n", "dtw", "path_length", "rho", "rho_net_time",
            "p", "n_eff", "p_eff", "q_eff", "p_net_time", "undefined"]  # fmt: skip
    texts["alignment.csv"] = _csv(
        cols,
        [[r[c] for c in cols] for r in results.alignment],
    )
    skeys = [
        "dtw_mean",
        "dtw_std",
        "rho_mean",
        "rho_std",
        "rho_net_time_mean",
        "p_median",
        "n_significant",
        "p_eff_median",
        "n_significant_eff",
        "n_discoveries_eff",
        "z_pooled",
        "p_pooled",
        "q_pooled",
        "z_pooled_net_time",
        "p_pooled_net_time",
        "q_pooled_net_time",
        "n_defined_eff",
        "n_defined",
        "n_trajectories",
    ]
    texts["table3.csv"] = _csv(
        ["mode", "category", *skeys, "notes"],
        [
            [m, c, *[v[k] for k in skeys], _joined(v)]
            for m, cats in results.summary.items()
            for c, v in cats.items()
        ],
    )
    dkeys = list(DELTA_CHANGE_KEYS)
    texts["delta_change.csv"] = _csv(
        ["category", *dkeys, "note"],
        [
            [
                c,
                *[v[k] for k in dkeys],
                "; ".join(x for x in (_note(list(v.values())), sign_change_note(v)) if x),
            ]
            for c, v in results.delta_change.items()
        ],
    )
    assert {*texts, "examples.npz", "analysis.json"} == set(RESULT_FILES)
    written = []

    def put() -> None:
        if marker.is_file():
            marker.unlink()
        for fname, text in texts.items():
            atomic_write_text(out / fname, text)
            written.append(out / fname)
        with atomic_path(out / "examples.npz") as tmp, open(tmp, "wb") as f:
            np.savez_compressed(f, **results.examples)
        written.append(out / "examples.npz")
        # (the digests of the files just written: a folder with one of them deleted or
        # changed since is not a finished analysis, results_are_of)
        files = file_digests(out, [p.name for p in written])
        atomic_write_text(marker, json.dumps({**data, "meta": {**data["meta"], "files": files}},
                                             indent=2) + "\n")  # fmt: skip

    if _locked:  # (the caller holds the lock: current_results)
        put()
    else:
        with output_lock(marker):  # (another writer of the folder: waited for, not mixed in)
            put()
    return [marker, *written]


def current_results(
    out_dir: str | os.PathLike[str],
    traces: Traces,
    trace_sha256: str,
    config: AnalysisConfig | None = None,
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The analysis in ``out_dir`` of ``traces`` (the trace file of SHA-256 ``trace_sha256``),
    as :func:`load_results` reads it, made first where the folder holds none that is of them
    (:func:`results_are_of`; ``config`` given, one of other settings is made again with it).

    The check and the read are done holding the folder's lock (that of
    :func:`write_results`), and so is the write of an analysis made (outside it: a second
    writer does not wait for the analysis, only for the write), after the check is made
    again: the results read are the ones checked. Checked, made and read without the lock
    (as the report did), another writer of the folder between (a second ``report`` of it with
    other settings, or of a trace file replaced meanwhile, an ``analyze`` into it) could
    replace the analysis just checked or written, and the report read that one: the tables of
    other settings or of another trace file beside its trace's Table 1 and figures. A folder
    that this process cannot write (read-only) is read without the lock, whose file it cannot
    make (a current analysis there was read before, and is still)."""
    out = Path(out_dir)
    made: AnalysisResults | None = None
    while True:
        read_only = out.is_dir() and not os.access(out, os.W_OK | os.X_OK)
        with contextlib.nullcontext() if read_only else output_lock(out / "analysis.json"):
            if results_are_of(out, trace_sha256, config):  # (another writer's, meanwhile)
                return load_results(out, traces)
            if made is not None:
                write_results(made, out, trace_sha256, _locked=True)
                return load_results(out, traces)
        made = analyze_traces(traces, config)


def results_are_of(
    out_dir: str | os.PathLike[str], trace_sha256: str, config: AnalysisConfig | None = None
) -> bool:
    """Whether ``out_dir`` holds a finished analysis of the trace file whose SHA-256 is
    ``trace_sha256`` (as :func:`write_results` records it, with every other file it wrote as
    it wrote it: the SHA-256 its ``meta.files`` records), made with
    the settings and definitions (:data:`RESULTS_VERSION`) this version has (an analysis
    recorded without one of them, as an earlier version wrote it, is not), and, when
    ``config`` is given, with those settings."""
    out = Path(out_dir)
    try:
        meta = json.loads((out / "analysis.json").read_text(encoding="utf-8"))["meta"]
        recorded = meta.get("trace_sha256")
        settings = meta.get("config")
        version = meta.get("results_version")
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False
    if version != RESULTS_VERSION or isinstance(version, bool):
        return False
    if not isinstance(settings, dict) or set(settings) != {f.name for f in fields(AnalysisConfig)}:
        return False
    # (as write_results records them: a numpy integer window is a JSON number there too)
    if config is not None and settings != json.loads(json.dumps(to_json_value(asdict(config)))):
        return False
    # (and every other file it wrote as it wrote it: one deleted or truncated by hand was kept)
    return recorded == trace_sha256 and changed_files(out, meta.get("files"), PRODUCTS) == []


#: The files of a results folder besides its marker, ``analysis.json``, which records their
#: SHA-256 (``meta.files``).
PRODUCTS = tuple(n for n in RESULT_FILES if n != "analysis.json")


def damaged_results(out_dir: str | os.PathLike[str]) -> str | None:
    """What is wrong with the files of an analysis in ``out_dir`` whose ``analysis.json``
    records them (:func:`gatetrace._io.damaged_products`), or None."""
    return damaged_products(out_dir, "analysis.json", PRODUCTS)


_AGAIN = "it is not as gatetrace analyze writes it (run it again)"


def _notes(v: Any, where: str) -> None:
    if not (isinstance(v, list) and all(isinstance(x, str) for x in v)):
        raise BadEntry(f"{where} is {short_repr(v)}, not a list of texts")


def _matrix(v: Any, where: str, k: int) -> None:
    if not (
        isinstance(v, list)
        and len(v) == k
        and all(
            isinstance(r, list) and len(r) == k and all(x is None or is_num(x) for x in r)
            for r in v
        )
    ):
        raise BadEntry(f"{where} is not a {k} × {k} matrix of numbers (null: undefined)")


#: The sections of an analysis.json besides meta, summary, correlation and alignment.
_SECTIONS = ("share_stats_pct", "uplift_stats_pct", "delta_change")
_STAT_KEYS = ("mean", "std", "cv_pct", "min", "max", "range")
_SUMMARY_KEYS = (
    "dtw_mean", "dtw_std", "rho_mean", "rho_std", "rho_net_time_mean", "p_median",
    "p_eff_median", "z_pooled", "p_pooled", "q_pooled", "z_pooled_net_time", "p_pooled_net_time",
    "q_pooled_net_time",
)  # fmt: skip
_SUMMARY_COUNTS = (
    "n_significant", "n_significant_eff", "n_discoveries_eff", "n_defined_eff", "n_defined",
)  # fmt: skip
_EXAMPLE_ARRAYS = {"priority": "f", "observation": "f", "steps": "iu", "path": "iu"}


def _check_analysis(data: dict[str, Any], traces: Traces | None) -> None:
    """The inner structure of an analysis.json, as the report reads it (raises :class:`BadEntry`
    naming the entry)."""
    meta = table(data["meta"], "meta")
    for k, check, what in (
        ("config", lambda v: isinstance(v, dict), "an object"),
        ("example_trajectory", is_int, "a trajectory id"),
        ("n_trajectories", is_count, "a count"),
        ("delta_lag_steps", is_count, "a count of steps"),
        ("fdr_family_size", is_count, "a count of tests"),
        ("dtw_definition", lambda v: isinstance(v, str), "a text"),
    ):
        entries(meta, "meta", (k,), check, what)
    known = {f.name for f in fields(AnalysisConfig)}
    try:  # (the settings the report prints and draws with: alpha, cost, delta_of, …)
        AnalysisConfig(**{k: v for k, v in meta["config"].items() if k in known})
    except GatetraceError as exc:
        raise BadEntry(f"meta.config: {exc}") from None
    for k in ("alpha", "cost"):
        if k not in meta["config"]:
            raise BadEntry(f"meta.config lacks {k!r}")
    if traces is not None and meta["example_trajectory"] not in traces.slices():
        raise BadEntry(
            f"meta.example_trajectory {meta['example_trajectory']} is not a trajectory of "
            "the traces analysed"
        )
    names = traces.meta.groups.names if traces is not None else None
    for sect in ("share_stats_pct", "uplift_stats_pct"):
        for c, row in table(data[sect], sect).items():
            entries(row, f"{sect}.{c}", _STAT_KEYS, is_stat, "a statistic")
    corr = table(data["correlation"], "correlation")
    entries(corr, "correlation", ("names",), lambda v: isinstance(v, list), "a list")
    if not all(isinstance(n, str) for n in corr["names"]):
        raise BadEntry("correlation.names is not a list of category names")
    if names is not None and tuple(corr["names"]) != tuple(names):
        raise BadEntry(
            f"correlation.names {corr['names']} are not the traces' observation groups "
            f"{list(names)}"
        )
    k = len(corr["names"])
    for key in ("spearman", "residual_spearman", "cair"):
        if key not in corr:
            raise BadEntry(f"correlation lacks {key!r}")
        _matrix(corr[key], f"correlation.{key}", k)
    entries(corr, "correlation", _CORR_KEYS, is_stat, "a statistic")
    if "notes" in corr:
        _notes(corr["notes"], "correlation.notes")
    left = corr.get("left_out", [])
    if not isinstance(left, list) or not all(n in corr["names"] for n in left):
        raise BadEntry("correlation.left_out is not a list of the correlation's category names")
    for s, x in table(
        corr.get("per_trajectory_summary", {}), "correlation.per_trajectory_summary"
    ).items():
        where = f"correlation.per_trajectory_summary.{s}"
        entries(x, where, ("mean", "std"), is_stat, "a statistic")
        entries(x, where, ("n_defined",), is_count, "a count")
        if "notes" in x:
            _notes(x["notes"], f"{where}.notes")
    rows = data["alignment"]
    if not isinstance(rows, list):
        raise BadEntry(f"alignment is a {type(rows).__name__}, not a list of rows")
    for i, r in enumerate(rows):
        where = f"alignment[{i}]"
        entries(r, where, ("trajectory",), is_int, "a trajectory id")
        entries(r, where, ("n",), is_count, "a count")
        entries(r, where, ("category", "mode", "undefined"), lambda v: isinstance(v, str), "a text")
        entries(r, where, ("dtw", "rho", "p", "n_eff", "p_eff", "q_eff", "rho_net_time",
                              "p_net_time"), is_stat,
                "a statistic")  # fmt: skip
        entries(r, where, ("path_length",), lambda v: v is None or is_count(v), "a count")
        if not r["undefined"] and (r["path_length"] is None or not is_num(r["dtw"])):
            raise BadEntry(f"{where} is defined but has no DTW distance and path length")
    for mode, cats in table(data["summary"], "summary").items():
        for c, x in table(cats, f"summary.{mode}").items():
            where = f"summary.{mode}.{c}"
            entries(x, where, _SUMMARY_KEYS, is_stat, "a statistic")
            entries(x, where, _SUMMARY_COUNTS, is_count, "a count")
            if "notes" not in x:
                raise BadEntry(f"{where} lacks 'notes'")
            _notes(x["notes"], f"{where}.notes")
    for c, x in table(data["delta_change"], "delta_change").items():
        entries(x, f"delta_change.{c}", DELTA_CHANGE_KEYS, is_stat, "a statistic")


def _check_examples(arrays: dict[str, np.ndarray], data: dict[str, Any]) -> None:
    """The example arrays of every defined alignment row of the example trajectory: 1-D
    priority, observation (real numbers) and steps (whole numbers) of one length, and an
    ``[L, 2]`` warping path of indices into them (raises :class:`BadEntry` naming the array)."""
    ex = data["meta"]["example_trajectory"]
    for r in data["alignment"]:
        if r["trajectory"] != ex or r["undefined"]:
            continue
        key = f"{r['category']}/{r['mode']}"
        got = {}
        for name, kinds in _EXAMPLE_ARRAYS.items():
            a = arrays.get(f"{key}/{name}")
            if a is None:
                raise BadEntry(f"the array {key}/{name} is missing")
            if a.dtype.kind not in kinds:
                want = "real numbers" if kinds == "f" else "whole numbers"
                raise BadEntry(f"the array {key}/{name} holds {a.dtype}, not {want}")
            got[name] = a
        n = got["priority"].shape
        if len(n) != 1 or n[0] < 2:
            raise BadEntry(f"the array {key}/priority has the shape {n}, not [n] with n ≥ 2")
        for name in ("observation", "steps"):
            if got[name].shape != n:
                raise BadEntry(
                    f"the array {key}/{name} has the shape {got[name].shape}, not that of "
                    f"{key}/priority {n}"
                )
        for name in ("priority", "observation"):
            if not np.all(np.isfinite(got[name])):
                raise BadEntry(f"the array {key}/{name} holds NaN or infinite values")
        path = got["path"]
        if path.ndim != 2 or path.shape[0] < 1 or path.shape[1] != 2:
            raise BadEntry(f"the array {key}/path has the shape {path.shape}, not [L, 2]")
        if path.min() < 0 or path.max() >= n[0]:
            raise BadEntry(f"the array {key}/path holds indices outside 0…{n[0] - 1}")


def load_results(
    out_dir: str | os.PathLike[str], traces: Traces | None = None
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Read ``analysis.json`` and ``examples.npz`` from ``out_dir``: (results dict, arrays).

    Their inner structure is checked as the report reads it (each table an object holding its
    keys, each matrix K × K, the example trajectory's arrays of their shapes and dtypes); an
    entry that is not is one :class:`GatetraceError` naming the file and the entry.
    ``traces``: those analysed, when known: the example trajectory must be one of theirs and
    the categories their observation groups."""
    out = Path(out_dir)
    jpath = out / "analysis.json"
    if not jpath.is_file():
        raise GatetraceError(f"{jpath} does not exist; run gatetrace analyze first")
    try:
        data = json.loads(jpath.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise GatetraceError(f"{jpath} is not valid JSON ({exc.msg})") from None
    if not isinstance(data, dict):
        raise GatetraceError(f"{jpath} is not a JSON object; it is not a gatetrace analysis")
    for key in ("meta", "summary", "correlation", "alignment", *_SECTIONS):
        if key not in data:
            raise GatetraceError(
                f"{jpath} lacks the section {key!r}; it is not a gatetrace analysis"
            )
    try:
        _check_analysis(data, traces)
    except BadEntry as exc:
        raise GatetraceError(f"{jpath}: {exc}; {_AGAIN}") from None
    npz = out / "examples.npz"
    if not npz.is_file():
        raise GatetraceError(f"{npz} is missing; run gatetrace analyze again")
    try:
        with np.load(npz) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        raise GatetraceError(
            f"{npz} is not readable ({exc}); run gatetrace analyze again"
        ) from None
    try:
        _check_examples(arrays, data)
    except BadEntry as exc:
        raise GatetraceError(f"{npz}: {exc}; {_AGAIN}") from None
    return data, arrays


def analyze_file(
    trace_path: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    config: AnalysisConfig | None = None,
) -> AnalysisResults:
    """Read a trace file, run the protocol, write the results to ``out_dir`` (a pipeline stage).

    The results record the SHA-256 of the bytes read and analysed, from the same read
    (:func:`~gatetrace.trace.schema.read_traces_sha256`), so where the file was replaced after
    a caller hashed it, the results name the file they are of."""
    from gatetrace.trace.schema import read_traces_sha256

    traces, sha = read_traces_sha256(trace_path)
    results = analyze_traces(traces, config)
    write_results(results, out_dir, trace_sha256=sha)
    return results
