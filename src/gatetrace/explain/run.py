"""The faithfulness check of one run's trace file, and its written results (docs/explain.md).

:func:`explain_run` loads a run's policy, checks the trace is that policy's, replays it, runs
the group ablation and the grouped integrated gradients, compares both with the gates and
returns an :class:`Explanation`; :func:`write_explanation` writes it into a folder (JSON, CSV
tables, a figure), built in a temporary folder beside it and renamed into place.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gatetrace import __version__
from gatetrace._io import (
    atomic_write_text,
    changed_files,
    check_swap_aside,
    check_writable_dir,
    csv_float,
    csv_text,
    damaged_products,
    file_digests,
    sha256_file,
    swap_in_folder,
)
from gatetrace._jsoncheck import BadEntry, entries, is_count, is_num, is_stat
from gatetrace.analysis.alignment import MAX_TREND_DEGREE
from gatetrace.analysis.undefined import Undefined, csv_cell, to_json_value
from gatetrace.errors import GatetraceError, check_kind
from gatetrace.explain.ablation import ABLATION_MODES, BASELINES, baseline, group_ablation
from gatetrace.explain.attribution import (
    COMPLETE_TO,
    IG_DOUBLINGS,
    grouped_integrated_gradients,
    is_complete,
)
from gatetrace.explain.compare import compare_with_gates, group_table
from gatetrace.explain.replay import check_trace_of, replay
from gatetrace.trace.schema import (
    Traces,
    check_row_order,
    read_traces_sha256,
    refuse_non_finite,
)

__all__ = [
    "EXPLAIN_VERSION",
    "RESULT_FILES",
    "ExplainConfig",
    "Explanation",
    "check_explainable",
    "check_results_folder",
    "damaged_explanation",
    "explain",
    "explain_run",
    "explanation_is_of",
    "is_replaceable_results_dir",
    "load_explanation",
    "load_run",
    "write_explanation",
]

#: The version of the results' definitions, recorded in ``explain.json``; the pipeline redoes
#: a result of another (or none): :func:`explanation_is_of`. 2: the ungated variant's
#: ``rank_share`` is undefined (version 1 wrote the group order as its rank); 3: the
#: over-time alignments have q* (their p* corrected for the many tests) and its count, and
#: per group the trajectories' p* pooled (signed Stouffer) with its q; 4: ρ net of time of
#: every over-time alignment and its median per group; 5: the p* of each ρ net of time, and
#: per group those pooled (signed Stouffer) with their q; 6: a step whose integrated gradients
#: are incomplete is attributed again with twice the nodes (``ig_doublings``), the replay runs
#: on the caller's thread count first (``checks.replay_threads``, ``replay_attempts``); 7:
#: equal values share the best rank (``rank_*``: they were ranked by group order), and a
#: trace flown with sensor faults lists them (``meta.faults``).
EXPLAIN_VERSION = 7
#: The files of a results folder; ``explain.json`` marks a finished one.
RESULT_FILES = ("explain.json", "groups.csv", "agreement.csv", "alignment.csv", "effects.csv",
                "explain.png")  # fmt: skip

Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class ExplainConfig:
    """Settings of a faithfulness check."""

    baseline: str = "mean"
    """Baseline of a masked group: ``mean`` (the trace's mean of its columns) or ``zero``."""
    mode: str = "step"
    """Ablation compared with the gates: ``step`` (real state from t − 1) or ``sequence``."""
    ig_steps: int = 32
    """Gauss–Legendre nodes of the integrated gradients; 0 skips them."""
    ig_doublings: int = IG_DOUBLINGS
    """Times an incomplete step's nodes are doubled (0: every step at ``ig_steps``)."""
    alpha: float = 0.05
    """Significance level of the count of trajectories with p* < α."""
    trend_degree: int = 1
    """Degree of the trend in the rank of time that ρ net of time takes out (1: a line, up to
    :data:`~gatetrace.analysis.alignment.MAX_TREND_DEGREE`), as ``AnalysisConfig``'s."""

    def __post_init__(self) -> None:
        if self.baseline not in BASELINES:
            raise GatetraceError(
                f"the baseline must be one of {', '.join(BASELINES)}, got {self.baseline!r}"
            )
        if self.mode not in ABLATION_MODES:
            raise GatetraceError(
                f"the ablation mode must be one of {', '.join(ABLATION_MODES)}, got {self.mode!r}"
            )
        n = self.ig_steps
        if isinstance(n, bool) or not isinstance(n, int) or not (n == 0 or 2 <= n <= 4096):
            raise GatetraceError(
                f"the IG steps must be 0 (no attributions) or a whole number in [2, 4096], "
                f"got {n!r}"
            )
        n = self.ig_doublings
        if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= 12:
            raise GatetraceError(f"the IG doublings must be a whole number in [0, 12], got {n!r}")
        a = self.alpha
        if isinstance(a, bool) or not isinstance(a, int | float) or not 0.0 < a < 1.0:
            raise GatetraceError(f"alpha must be a number in (0, 1), got {a!r}")
        d = self.trend_degree
        if isinstance(d, bool) or not isinstance(d, int) or not 1 <= d <= MAX_TREND_DEGREE:
            raise GatetraceError(
                f"the trend degree must be a whole number in [1, {MAX_TREND_DEGREE}], got {d!r}"
            )


@dataclass
class Explanation:
    """Everything a faithfulness check found (see :func:`explain`)."""

    meta: dict[str, Any]
    groups: tuple[str, ...]
    trajectory: np.ndarray
    step: np.ndarray
    shares: np.ndarray
    tv: np.ndarray
    kl: np.ndarray
    dvalue: np.ndarray
    ig: np.ndarray | None
    table: list[dict[str, Any]]
    comparison: dict[str, Any]
    checks: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return to_json_value({
            "meta": self.meta, "checks": self.checks, "groups": self.table,
            "comparison": self.comparison,
        })  # fmt: skip


def explain(
    policy: torch.nn.Module,
    traces: Traces,
    config: ExplainConfig | None = None,
    *,
    model_sha256: str | None = None,
    where: str = "the trace",
    progress: Progress | None = None,
) -> Explanation:
    """Check that ``traces`` are ``policy``'s (checksum, groups, actions, the replayed action
    probabilities), then measure and compare (docs/explain.md)."""
    check_kind(config, (ExplainConfig, type(None)), "the explain config")
    check_kind(
        traces, Traces, "the traces to explain", "read_traces(path); explain_run takes a path"
    )
    cfg = config or ExplainConfig()
    check_explainable(traces, policy, model_sha256, where)
    rep = replay(policy, traces, where)
    base = baseline(traces.obs, cfg.baseline)

    def stage(name: str) -> Callable[[int, int], None] | None:
        return None if progress is None else (lambda i, n: progress(name, i, n))

    ab = group_ablation(policy, rep, base, cfg.mode, progress=stage(f"{cfg.mode} ablation"))
    att = None
    if cfg.ig_steps:
        att = grouped_integrated_gradients(
            policy, rep, base, cfg.ig_steps, doublings=cfg.ig_doublings,
            progress=stage("integrated gradients"),
        )  # fmt: skip
    names = tuple(policy.config.groups.names)
    shares = rep.shares.double().numpy()
    gated = policy.config.variant != "ungated"
    effects = {"ablation": ab.tv}
    if att is not None:
        effects["ig"] = np.abs(att.ig)
    obs = np.asarray(traces.obs, dtype=np.float32)
    unmoved = tuple(
        g.name for g in policy.config.groups
        if bool(np.all(obs[:, g.start : g.stop] == base[g.start : g.stop]))
    )  # fmt: skip
    # (of those, the groups at 0 throughout: the other baseline, mean or zero, is 0 there too)
    zero = tuple(
        g.name for g in policy.config.groups
        if g.name in unmoved and not np.any(obs[:, g.start : g.stop])
    )  # fmt: skip
    comparison = compare_with_gates(
        shares,
        effects,
        rep.slices,
        names,
        gated=gated,
        alpha=cfg.alpha,
        exclude=unmoved,
        trend_degree=cfg.trend_degree,
    )
    checks: dict[str, Any] = {
        "replay_max_prob_error": rep.max_prob_error,
        "replay_threads": rep.threads,
        "replay_attempts": [{"threads": n, "max_prob_error": e} for n, e in rep.attempts],
    }
    if att is not None:
        gap = att.f_input - att.f_baseline
        d = np.abs(att.delta)
        counts, rows = np.unique(att.nodes, return_counts=True)
        checks["ig_completeness"] = {
            "max_abs_delta": float(d.max()),
            "median_abs_delta": float(np.median(d)),
            "median_abs_gap": float(np.median(np.abs(gap))),
            "fraction_within_1pct": float(np.mean(is_complete(att.delta, gap))),
            "fraction_within_1pct_first": float(np.mean(is_complete(att.delta_first, gap))),
            "rows_by_nodes": {str(int(n)): int(m) for n, m in zip(counts, rows, strict=True)},
            "note": "delta = Σ_k IG_k − (f(o_t) − f(b)), Captum's convergence delta; "
            f"fraction_within_1pct: rows with |delta| ≤ {COMPLETE_TO:.0%} of "
            "max(|f(o_t) − f(b)|, 1), _first: at ig_steps nodes, before the incomplete rows' "
            "nodes were doubled; rows_by_nodes: the rows of each node count",
        }
    meta = {
        "package_version": __version__,
        "results_version": EXPLAIN_VERSION,
        "variant": str(policy.config.variant),
        "model_sha256": model_sha256,
        "trace_model_sha256": traces.meta.model_sha256,
        "config": asdict(cfg),
        "baseline_values": [float(v) for v in base],
        "n_rows": rep.n_rows,
        "n_trajectories": len(rep.slices),
        "groups": list(names),
    }
    faults = _trace_faults(traces)
    if faults:  # (every measure is of the faulty readings the policy saw, its obs columns)
        meta["faults"] = faults
    return Explanation(
        meta=meta, groups=names, trajectory=np.asarray(traces.trajectory),
        step=np.asarray(traces.step), shares=shares, tv=ab.tv, kl=ab.kl, dvalue=ab.dvalue,
        ig=None if att is None else att.ig,
        table=group_table(
            names, shares, ab.tv, ab.kl, ab.dvalue, None if att is None else att.ig, unmoved,
            zero, gated=gated,
        ),
        comparison=comparison, checks=checks,
    )  # fmt: skip


def _trace_faults(traces: Traces) -> list[str]:
    """The sensor faults a trace was flown with (its metadata's ``config.rollout.faults``, each
    as its ``spec`` text), empty for a clean one."""
    rollout = (traces.meta.config or {}).get("rollout")
    faults = rollout.get("faults") if isinstance(rollout, dict) else None
    if not isinstance(faults, list):
        return []
    return [str(f.get("spec", f)) if isinstance(f, dict) else str(f) for f in faults]


def check_explainable(
    traces: Traces, policy: torch.nn.Module, model_sha256: str | None, where: str
) -> None:
    """What :func:`explain` checks before it replays ``traces`` (``where``: the file, for
    errors): that they are ``policy``'s (:func:`check_trace_of`), that their rows are in
    order (:func:`~gatetrace.trace.schema.check_row_order`: the replay feeds each trajectory's
    rows as its steps) and that every observation is finite."""
    check_trace_of(traces, policy, model_sha256, where)
    check_row_order(traces, where)
    _check_finite_obs(traces, where)


def _check_finite_obs(traces: Traces, where: str) -> None:
    """One :class:`GatetraceError` naming the column, row, trajectory and step of the first NaN
    or infinite observation of ``traces``: the replay feeds every observation to the policy,
    which refused it as "observation holds 1 NaN or infinite entry, the first at index (0, 0)",
    an index into one replayed step, not a place in the trace file."""
    columns = [f"obs_{i:02d}" for i in range(np.shape(traces.obs)[1])]
    refuse_non_finite(
        traces, traces.obs, columns, where,
        "in the observations, which the replay gives the policy, and it needs finite inputs",
    )  # fmt: skip


def load_run(run: str | os.PathLike[str], sha256: str | None = None) -> tuple[torch.nn.Module, str]:
    """The policy of a run folder (its ``model.safetensors``, else its newest checkpoint) or
    of a model file, as ``gatetrace rollout`` loads it, and the file's SHA-256 (hashed before
    and after the policy is read; ``sha256``: the digest a caller already has, which the file
    must still have after it is read, one hash instead of two)."""
    from gatetrace.train.checkpoint import load_policy, model_file

    run = Path(run)
    if not run.exists():
        raise GatetraceError(f"run {run} does not exist (a run folder or a model file)")
    file = model_file(run)
    before = sha256 if sha256 is not None else (sha256_file(file) if file.is_file() else None)
    policy, _ = load_policy(file)
    sha = sha256_file(file)
    if sha != before:
        when = "since it was checked" if sha256 is not None else "while the policy was read from it"
        raise GatetraceError(f"{file} changed {when}; try again")
    return policy, sha


def explain_run(
    run: str | os.PathLike[str],
    traces: str | os.PathLike[str],
    config: ExplainConfig | None = None,
    progress: Progress | None = None,
    *,
    model_sha256: str | None = None,
    read: tuple[Traces, str] | None = None,
) -> Explanation:
    """:func:`explain` of the policy of ``run`` and the trace file ``traces``. A caller that
    has hashed the files passes what it has, so they are not hashed again: ``model_sha256``,
    the model file's digest (:func:`load_run`), and ``read``, the traces of ``traces`` and the
    SHA-256 of the bytes they were read from (:func:`~gatetrace.trace.schema.read_traces_sha256`),
    which are then not read again."""
    check_kind(config, (ExplainConfig, type(None)), "the explain config")
    policy, sha = load_run(run, model_sha256)
    tr, trace_sha = read if read is not None else read_traces_sha256(traces)
    ex = explain(
        policy, tr, config, model_sha256=sha, where=f"trace file {traces}", progress=progress
    )
    ex.meta["trace_sha256"] = trace_sha
    ex.meta["run"] = Path(run).name
    ex.meta["traces"] = Path(traces).name
    return ex


def explanation_is_of(
    folder: str | os.PathLike[str], trace_sha256: str, model_sha256: str, config: ExplainConfig
) -> bool:
    """Whether ``folder`` holds a finished result of this version's definitions for the trace
    file and the model file of these checksums, made with ``config`` (a folder made by hand
    with other settings is not the pipeline's), with every file beside ``explain.json`` as it
    was written (the SHA-256 its ``meta.files`` records: a table deleted or truncated by hand
    was kept)."""
    path = Path(folder) / "explain.json"
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))["meta"]
        return bool(
            meta["results_version"] == EXPLAIN_VERSION
            and meta["trace_sha256"] == trace_sha256
            and meta["model_sha256"] == model_sha256
            # (a result made before the trend degree was a setting took out a line)
            and {"trend_degree": 1, **meta["config"]} == asdict(config)
            and changed_files(folder, meta.get("files"), PRODUCTS) == []
        )
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False


#: The files of a results folder besides ``explain.json``, which records their SHA-256.
PRODUCTS = tuple(n for n in RESULT_FILES if n != "explain.json")


def damaged_explanation(folder: str | os.PathLike[str]) -> str | None:
    """What is wrong with the files of a result in ``folder`` whose ``explain.json`` records
    them (:func:`gatetrace._io.damaged_products`), or None."""
    return damaged_products(folder, "explain.json", PRODUCTS)


def _is_level(v: Any) -> bool:
    """A significance level: a number in (0, 1)."""
    return is_num(v) and 0.0 < v < 1.0


def _is_stat(v: Any) -> bool:
    """A number or ``{"undefined": reason}`` (no null: every statistic here is written)."""
    return is_stat(v, nullable=False)


def load_explanation(folder: str | os.PathLike[str]) -> dict[str, Any]:
    """Read ``folder/explain.json`` with the inner structure the report reads checked: the
    metadata, the group table, the rank agreement across groups and the alignment over time
    (a measure left out with ``--ig-steps 0`` may be absent). A result whose
    ``meta.results_version`` is not :data:`EXPLAIN_VERSION` has only its metadata checked (its
    definitions, and so its structure, are another version's): the caller says what such a
    result means to it. A file that is not so is one :class:`GatetraceError` naming the file
    and the entry."""
    path = Path(folder) / "explain.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise GatetraceError(f"{path} cannot be read ({exc.strerror or exc})") from None
    except ValueError as exc:
        raise GatetraceError(f"{path} is not valid JSON ({exc})") from None
    try:
        if not isinstance(data, dict):
            raise BadEntry("it is not a JSON object")
        entries(data, "the file", ("meta", "groups", "comparison"), lambda v: True, "")
        entries(data, "the file", ("checks",), lambda v: isinstance(v, dict), "an object")
        meta = data["meta"]
        entries(meta, "meta", ("trace_sha256", "model_sha256", "variant"),
                 lambda v: isinstance(v, str), "a text")  # fmt: skip
        entries(meta, "meta", ("results_version",), is_count, "a version number")
        entries(meta, "meta", ("config",), lambda v: isinstance(v, dict), "an object")
        entries(meta["config"], "meta.config", ("alpha",), _is_level, "a number in (0, 1)")
        if meta["results_version"] != EXPLAIN_VERSION:
            return data  # (of other definitions, so of another structure: the caller says so)
        if not isinstance(data["groups"], list) or not data["groups"]:
            raise BadEntry("groups is not a list of group rows")
        # (the ungated variant has no rank by share: undefined, or, in a result of version 1,
        # the group order, which the reader is told to make again)
        ungated = meta["variant"] == "ungated"
        rank_what = "a rank or undefined (ungated)" if ungated else "a rank"

        def rank_share(v: Any) -> bool:
            return is_count(v) or (ungated and isinstance(v, dict) and is_stat(v))

        # (the attributions' columns are in every row or in none: --ig-steps 0 leaves them out)
        with_ig = isinstance(data["groups"][0], dict) and "abs_ig_fraction" in data["groups"][0]
        for i, row in enumerate(data["groups"]):
            where = f"groups[{i}]"
            entries(row, where, ("group", "note"), lambda v: isinstance(v, str), "a text")
            entries(row, where, ("mean_share", "tv_fraction"), _is_stat, "a statistic")
            entries(row, where, ("rank_tv",), is_count, "a rank")
            entries(row, where, ("rank_share",), rank_share, rank_what)
            if with_ig:
                entries(row, where, ("abs_ig_fraction",), _is_stat, "a statistic")
                entries(row, where, ("rank_abs_ig",), is_count, "a rank")
            elif "abs_ig_fraction" in row or "rank_abs_ig" in row:
                raise BadEntry(f"{where} has the |IG| columns that groups[0] lacks")
        comp = data["comparison"]
        entries(comp, "comparison", ("across_groups", "over_time"),
                 lambda v: isinstance(v, dict), "an object")  # fmt: skip
        across = comp["across_groups"]
        entries(across, "comparison.across_groups", ("pooled", "left_out"),
                 lambda v: isinstance(v, dict), "an object")  # fmt: skip
        for m, x in across["pooled"].items():
            where = f"comparison.across_groups.pooled.{m}"
            entries(x, where, ("rho_mean", "rho_std", "rho_of_means", "p_of_means"),
                     _is_stat, "a statistic")  # fmt: skip
            entries(x, where, ("n_defined", "n_trajectories"), is_count, "a count")
        if not all(isinstance(v, str) for v in across["left_out"].values()):
            raise BadEntry("comparison.across_groups.left_out is not of reasons")
        entries(comp["over_time"], "comparison.over_time", ("summary",),
                 lambda v: isinstance(v, dict), "an object")  # fmt: skip
        for g, x in comp["over_time"]["summary"].items():
            where = f"comparison.over_time.summary.{g}"
            entries(x, where, ("rho_median", "rho_net_time_median", "p_eff_median", "p_pooled",
                               "q_pooled", "p_pooled_net_time", "q_pooled_net_time"), _is_stat,
                    "a statistic")  # fmt: skip
            entries(x, where, ("n_significant_eff", "n_discoveries_eff", "n_defined_eff",
                               "n_trajectories"), is_count, "a count")  # fmt: skip
        entries(data["checks"], "checks", ("replay_max_prob_error",), is_num, "a number")
        ig = data["checks"].get("ig_completeness")
        if ig is not None:
            entries(ig, "checks.ig_completeness", ("fraction_within_1pct",), _is_stat,
                     "a number")  # fmt: skip
    except BadEntry as exc:
        raise GatetraceError(f"{path}: {exc}; it is not an explain result of this version "
                             "(make it again with gatetrace explain)") from None  # fmt: skip
    return data


def _csv(header: list[str], rows: list[list[Any]]) -> str:
    # (every float read back is the number computed; the JSON holds the same)
    return csv_text(header, rows, csv_cell)


def _note(row: dict[str, Any]) -> str:
    return "; ".join(sorted({v.reason for v in row.values() if isinstance(v, Undefined)}))


def _tables(ex: Explanation) -> dict[str, str]:
    out = {}  # (every float as the number computed, p's too: csv_float; a p rounded to 6
    # digits read back as another number, and p's closer than that as ties)
    cols = [c for c in ex.table[0] if c != "note"]
    out["groups.csv"] = _csv(
        [*cols, "note"],
        [
            [r[c] for c in cols] + ["; ".join(x for x in (r["note"], _note(r)) if x)]
            for r in ex.table
        ],
    )
    rows = ex.comparison["across_groups"]["per_trajectory"]
    out["agreement.csv"] = _csv(
        ["trajectory", "measure", "rho", "p", "note"],
        [[r["trajectory"], r["measure"], r["rho"], r["p"], _note(r)] for r in rows],
    )
    rows = ex.comparison["over_time"]["rows"]
    cols = ["trajectory", "group", "n", "rho", "rho_net_time", "p", "n_eff", "p_eff", "q_eff",
            "p_net_time"]  # fmt: skip
    out["alignment.csv"] = _csv(
        [*cols, "note"],
        [[r[c] for c in cols] + [_note(r)] for r in rows],
    )
    header = ["trajectory", "step"]
    blocks = [("share", ex.shares), ("tv", ex.tv), ("kl", ex.kl), ("dvalue", ex.dvalue)]
    if ex.ig is not None:
        blocks.append(("ig", ex.ig))
    for prefix, _ in blocks:
        header += [f"{prefix}_{g}" for g in ex.groups]
    data = np.concatenate([b for _, b in blocks], axis=1).astype(np.float64)
    # (as read back, each number is the one measured: written to 9 significant digits, the TVs
    # near 1 all read "1", and a rank correlation from the file was not explain's own)
    out["effects.csv"] = csv_text(
        header,
        (
            [int(t), int(s), *map(csv_float, row.tolist())]
            for t, s, row in zip(ex.trajectory, ex.step, data, strict=True)
        ),
    )
    return out


def _figure(ex: Explanation, path: Path) -> None:
    """Per group: mean share, fraction of the total mean TV, fraction of the total mean |IG|."""
    from matplotlib.figure import Figure

    names = ex.groups
    x = np.arange(len(names))
    gated = ex.meta["variant"] != "ungated"
    # (the ungated variant's shares are all 1/K: no gates, which its figure said it set against)
    share = "mean share p̄_k" if gated else "mean share p̄_k (1/K: no gates)"
    bars = [(share, [r["mean_share"] for r in ex.table])]
    bars.append(("mean TV, fraction of all groups'", [r.get("tv_fraction") for r in ex.table]))
    if ex.ig is not None:
        ig = [r.get("abs_ig_fraction") for r in ex.table]
        bars.append(("mean |IG|, fraction of all groups'", ig))
    fig = Figure(figsize=(max(6.0, 1.1 * len(names) + 2), 4.0))
    ax = fig.add_subplot()
    width = 0.8 / len(bars)
    for i, (label, vals) in enumerate(bars):
        v = [float(a) if not isinstance(a, Undefined) and a is not None else np.nan for a in vals]
        ax.bar(x + (i - (len(bars) - 1) / 2) * width, v, width, label=label)
    ax.set_xticks(x, names)
    ax.set_ylabel("fraction")
    mode = ex.meta["config"]["mode"]
    if gated:
        title = f"{ex.meta['variant']}: gates against {mode} ablation"
    else:
        title = f"{ex.meta['variant']} (no gates to compare): {mode} ablation"
    title += " and integrated gradients" if ex.ig is not None else ""
    ax.set_title(title + f" (baseline: {ex.meta['config']['baseline']})", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _is_results_dir(path: Path) -> bool:
    return (
        path.is_dir()
        and (path / "explain.json").is_file()
        and all(p.name in RESULT_FILES for p in path.iterdir())
    )


def is_replaceable_results_dir(path: str | os.PathLike[str]) -> bool:
    """Whether :func:`write_explanation` may write at ``path``: nothing is there, or an empty
    folder, or a folder holding an earlier result and nothing else."""
    path = Path(path)
    if not path.exists():
        return True
    return path.is_dir() and (not any(path.iterdir()) or _is_results_dir(path))


def check_results_folder(out_dir: str | os.PathLike[str]) -> Path:
    """Refuse (one :class:`GatetraceError`; creates nothing) a results folder that
    :func:`write_explanation` would not replace, so that a caller can refuse it before the
    work: a file, a path below a file, a folder holding other than an earlier result, and a
    file or a link where the swap moves an earlier result aside
    (:func:`~gatetrace._io.check_swap_aside`, refused otherwise only after the work)."""
    out = check_writable_dir(Path(out_dir))
    if not is_replaceable_results_dir(out):
        raise GatetraceError(
            f"{out} exists and is not an earlier explain result (explain.json and its tables "
            "only); name another folder"
        )
    check_swap_aside(out)
    return out


def write_explanation(ex: Explanation, out_dir: str | os.PathLike[str]) -> Path:
    """Write ``ex`` into ``out_dir`` (:data:`RESULT_FILES`): built in a temporary folder beside
    it, then renamed into place, so a failure leaves nothing half-written; an existing folder
    is replaced only if it holds an earlier result and nothing else
    (:func:`check_results_folder`). Returns the JSON's path."""
    check_kind(ex, Explanation, "the explanation to write", "explain_run makes one")
    out = check_results_folder(out_dir)

    def fill(tmp: Path) -> None:
        tables = _tables(ex)
        for name, text in tables.items():
            atomic_write_text(tmp / name, text)
        _figure(ex, tmp / "explain.png")
        # (the digests of the files written: a folder with one deleted or changed since is not
        # a finished result, explanation_is_of)
        files = file_digests(tmp, [*tables, "explain.png"])
        data = ex.to_dict()
        data["meta"] = {**data["meta"], "files": files}
        atomic_write_text(tmp / "explain.json", json.dumps(data, indent=2) + "\n")

    swap_in_folder(out, fill)
    return out / "explain.json"
