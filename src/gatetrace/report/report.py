"""The report: every figure and table of the protocol with the run's metadata, as HTML and Markdown.

Input is a pipeline folder (docs/architecture.md), or trace files (:func:`write_trace_report`)::

    RUN_DIR/train/<variant>/metrics.csv     training curves (optional)
    RUN_DIR/traces/<variant>.parquet        priority traces (at least one)
    RUN_DIR/analysis/<variant>/             analysis results (made from the trace if missing)

Output: ``RUN_DIR/report/report.html``, ``report.md`` and ``figures/*.png``. Both documents refer
to the PNGs by relative path (``figures/…``) rather than embedding them: one set of images
serves both formats, the Markdown renders on any forge or editor, the HTML stays small, and the
folder can be copied or archived as a unit. The report folder is built beside the target and
swapped in at the end, so a failed run leaves the previous report as it was.
"""

from __future__ import annotations

import html
import json
import math
import os
import re
import shlex
import shutil
import tempfile
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np

from gatetrace import __version__
from gatetrace._io import (
    atomic_write_text,
    check_writable_dir,
    sha256_file,
    swap_in_folder,
)
from gatetrace.analysis.alignment import EXACT_P_MAX_N, format_p
from gatetrace.analysis.protocol import (
    ABS_RHO_PCT_MIN,
    DELTA_CHANGE_KEYS,
    AnalysisConfig,
    current_results,
    left_out_note,
    results_are_of,
    sign_change_note,
)
from gatetrace.analysis.stats import uplift, uplift_cv_note
from gatetrace.errors import GatetraceError, check_kind, counted, noun
from gatetrace.groups import URBAN_DRONE_GROUPS
from gatetrace.report import figures as F
from gatetrace.trace.schema import Traces, checked_extra, read_traces_sha256

__all__ = ["Report", "build_report", "trace_labels", "write_report", "write_trace_report"]

VARIANT_ORDER = ("ungated", "constrained", "unconstrained")
CONVERGENCE_THRESHOLD = 0.95


@dataclass
class Report:
    """A report as an ordered list of blocks: ("h", level, text), ("p", text),
    ("table", caption, header, rows), ("fig", caption, relative path)."""

    title: str
    blocks: list[tuple] = field(default_factory=list)

    def h(self, level: int, text: str) -> None:
        self.blocks.append(("h", level, text))

    def p(self, text: str) -> None:
        self.blocks.append(("p", text))

    def table(self, caption: str, header: list[str], rows: list[list[Any]]) -> None:
        self.blocks.append(("table", caption, header, [[_cell(v) for v in r] for r in rows]))

    def fig(self, caption: str, rel: str) -> None:
        self.blocks.append(("fig", caption, rel))

    @property
    def figures(self) -> list[str]:
        return [b[2] for b in self.blocks if b[0] == "fig"]

    @property
    def tables(self) -> list[str]:
        return [b[1] for b in self.blocks if b[0] == "table"]

    def markdown(self) -> str:
        out = [f"# {self.title}", ""]
        for b in self.blocks:
            if b[0] == "h":
                out += ["#" * (b[1] + 1) + " " + b[2], ""]
            elif b[0] == "p":
                out += [b[1], ""]
            elif b[0] == "table":
                _, cap, header, rows = b
                # a line break (a trace's own config value) would end the table row
                esc = lambda s: " ".join(str(s).splitlines()).replace("|", "\\|")  # noqa: E731
                out += [
                    f"**{cap}**",
                    "",
                    "| " + " | ".join(map(esc, header)) + " |",
                    "|" + "---|" * len(header),
                ]
                out += ["| " + " | ".join(map(esc, r)) + " |" for r in rows]
                out.append("")
            elif b[0] == "fig":
                # a bracket of a trace name ("x]y") would end the alt text and break the link
                alt = b[1].replace("\\", "\\\\").replace("[", "\\[").replace("]", "\\]")
                out += [f"![{alt}]({quote(b[2])})", "", f"*{b[1]}*", ""]
        return "\n".join(out)

    def html(self) -> str:
        e = html.escape
        out = [
            "<!DOCTYPE html>",
            '<html lang="en"><head><meta charset="utf-8">',
            f"<title>{e(self.title)}</title>",
            "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;"
            "line-height:1.45}table{border-collapse:collapse;margin:.5em 0 1.5em;font-size:.85em}"
            "td,th{border:1px solid #bbb;padding:3px 7px;text-align:right}th{background:#eee}"
            "td:first-child,th:first-child{text-align:left}caption{font-weight:bold;text-align:left;"
            "padding:.3em 0}figure{margin:1em 0 "
            "2em}img{max-width:100%}figcaption{font-style:italic;"
            "font-size:.9em}</style></head><body>",
            f"<h1>{e(self.title)}</h1>",
        ]
        for b in self.blocks:
            if b[0] == "h":
                out.append(f"<h{b[1] + 1}>{e(b[2])}</h{b[1] + 1}>")
            elif b[0] == "p":
                out.append(f"<p>{_inline_html(b[1])}</p>")
            elif b[0] == "table":
                _, cap, header, rows = b
                out.append(f"<table><caption>{e(cap)}</caption><tr>")
                out.append("".join(f"<th>{e(str(h))}</th>" for h in header) + "</tr>")
                for r in rows:
                    out.append("<tr>" + "".join(f"<td>{e(str(v))}</td>" for v in r) + "</tr>")
                out.append("</table>")
            elif b[0] == "fig":
                out.append(
                    f'<figure><img src="{e(quote(b[2]))}" alt="{e(b[1])}">'
                    f"<figcaption>{e(b[1])}</figcaption></figure>"
                )
        out.append("</body></html>")
        return "\n".join(out) + "\n"


def _inline_html(text: str) -> str:
    """A paragraph's text in HTML: escaped, with the Markdown of its bold (``**v**``, a
    variant's name in the summary) and code (`` `gatetrace explain …` ``) as such (the HTML
    showed the asterisks and backticks as they are)."""
    out = re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", html.escape(text))
    return re.sub(r"`([^`]+)`", r"<code>\1</code>", out)


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, dict) and "undefined" in v:
        return "undefined"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return "undefined"
        return f"{v:.3g}" if (abs(v) < 1e-3 and v != 0) else f"{v:.3f}"
    return str(v)


def _p_cell(v: Any, alpha: float) -> Any:
    """A p-value's table cell: printed so that it reads on the same side of 0.05, 0.01, 0.001
    and ``alpha`` as it is (:func:`~gatetrace.analysis.alignment.format_p`; "0.050" for
    0.04999 misread the test)."""
    return format_p(v, alpha) if isinstance(v, float) else v


def _flatten(d: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """Nested settings as sorted ``(dotted.key, value)`` pairs."""
    out: list[tuple[str, Any]] = []
    for k in sorted(d):
        v = d[k]
        if isinstance(v, dict) and v:
            out += _flatten(v, f"{prefix}{k}.")
        else:
            out.append((f"{prefix}{k}", v))
    return out


def _short(v: Any, limit: int = 100) -> str:
    """A setting's value as a table cell: JSON null (not set: no stop, no cap, a preference
    drawn per episode) as "–", a list or object as JSON (they read "None", Python's word)."""
    if v is None:
        return "–"
    s = (
        json.dumps(v, ensure_ascii=False, default=str)
        if isinstance(v, list | tuple | dict)
        else str(v)
    )
    return s if len(s) <= limit else s[: limit - 1] + "…"


def _order(names: list[str]) -> list[str]:
    return sorted(names, key=lambda n: (VARIANT_ORDER.index(n) if n in VARIANT_ORDER else 99, n))


def _convergence(m: dict[str, np.ndarray]) -> tuple[Any, Any]:
    """(episodes at which the cumulative success rate stays above 95 % to the end, or None)."""
    rate = m.get("Success/Cumulative Rate")
    eps = m.get("episodes")
    if rate is None or eps is None or rate.size == 0:
        return None, None
    below = np.nonzero(~(rate > CONVERGENCE_THRESHOLD))[0]
    first = 0 if below.size == 0 else int(below[-1]) + 1
    if first >= rate.size:
        return None, float(rate[-1])
    return float(eps[first]), float(rate[-1])


def _final(m: dict[str, np.ndarray], column: str, why: str) -> Any:
    """Table 4's final value of ``column`` (the last metrics row's): "not in metrics.csv" where
    the metrics lack the column, "undefined (``why``)" where the last row holds no value."""
    if column not in m:
        return "not in metrics.csv"
    v = float(m[column][-1])
    return v if math.isfinite(v) else f"undefined ({why})"


#: The metrics column of a run with a start curriculum that holds the rolling success rate of
#: the episodes begun at the current reach (the trainer's; ``Success/Rolling Rate`` counts
#: every episode, those begun at lower reaches too).
AT_REACH = "Curriculum/Rolling Rate At Reach"


def _rolling_column(m: dict[str, np.ndarray]) -> str:
    """The metrics column whose rolling success rate Table 4 reads: of a run with a curriculum
    (its metrics hold :data:`AT_REACH`), that one, else ``Success/Rolling Rate``."""
    return AT_REACH if AT_REACH in m else "Success/Rolling Rate"


def _rolling_first(m: dict[str, np.ndarray]) -> float | None:
    """Episodes at the first metrics row whose rolling success rate reaches 95 %, or None.
    With a curriculum, the rate of the episodes begun at the task's reach (:data:`AT_REACH`
    on the rows at ``Curriculum/Start Reach`` 1), as the run's summary counts them: the
    rolling rate of every episode reached 95 % on the easy starts of lower reaches."""
    column = _rolling_column(m)
    rate, eps = m.get(column), m.get("episodes")
    if rate is None or eps is None:
        return None
    if column == AT_REACH:
        reach = m.get("Curriculum/Start Reach")
        at_task = reach >= 1.0 if reach is not None else np.ones(rate.shape, dtype=bool)
        rate = np.where(at_task, rate, np.nan)  # (a level's own rate, at a lower reach)
    hit = np.nonzero(rate >= CONVERGENCE_THRESHOLD)[0]
    return float(eps[hit[0]]) if hit.size else None


def _unreached(m: dict[str, np.ndarray], own: Any, column: str) -> str:
    """What Table 4 says of an episode that is not there: "not reached" where the run's
    summary or the metrics' ``column`` (with the episode counts) says so, else that the
    metrics do not hold it (a metrics.csv without the rate tells nothing of convergence)."""
    known = own is not None or (column in m and "episodes" in m)
    return "not reached" if known else "not in metrics.csv"


def _summary_episodes(path: Path) -> tuple[Any, Any] | None:
    """The run's own per-episode convergence figures (the cumulative criterion's episode, the
    first 95 % rolling window's episode; each None when not reached) from its summary.json,
    or None when the run folder has no summary."""
    if not path.is_file():
        return None
    try:
        summary = json.loads(path.read_text())
        cumulative = summary["converged_episode_cumulative"]
        rolling = summary["converged_episode_rolling"]
    except (OSError, ValueError, KeyError, TypeError):
        raise GatetraceError(
            f"{path} is not a training summary (converged_episode_cumulative and "
            "converged_episode_rolling are needed)"
        ) from None
    for v in (cumulative, rolling):
        if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 0):
            raise GatetraceError(f"{path}: the convergence episodes must be counts or null")
    return cumulative, rolling


#: Table 4b's rows from a run's summary.json: (label, key).
_SUMMARY_ROWS = (
    ("env steps trained (summary.json)", "env_steps"),
    ("episodes (summary.json)", "episodes"),
    ("PPO updates (summary.json)", "updates"),
    ("interrupted (summary.json)", "interrupted"),
    ("stopped early (summary.json)", "stopped_early"),
)


def _run_record(run: Path) -> tuple[dict[str, Any], dict[str, Any]] | None:
    """A training run folder's config.json and summary.json (``{}`` without a summary: an
    unfinished run), or None without a config.json; a file that is not a JSON object is one
    error naming it."""
    out = []
    for name in ("config.json", "summary.json"):
        path = run / name
        if not path.is_file():
            if name == "config.json":
                return None
            out.append({})
            continue
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            data = None
        if not isinstance(data, dict):
            raise GatetraceError(
                f"{path} is not a training run's {name} (a JSON object); the report names the "
                "settings of the run that made the traces from it"
            )
        out.append(data)
    return out[0], out[1]


def _provenance_rows(records: dict[str, tuple[dict[str, Any], dict[str, Any]] | None]) -> list:
    """Table 4b: a row per setting of the training runs, a column per variant."""
    flat = {v: None if r is None else (dict(_flatten(r[0])), r[1]) for v, r in records.items()}

    def cells(get: Callable[[dict[str, Any], dict[str, Any]], Any]) -> list[Any]:
        return ["(no config.json)" if f is None else get(*f) for f in flat.values()]

    def key(k: str, missing: str = "(not in config.json)") -> Callable[..., Any]:
        return lambda c, _s: _short(c[k]) if k in c else missing

    def recipe(c: dict[str, Any], _s: Any) -> str:
        if "recipe" not in c:
            return "(name not recorded; its options are below)"
        return "(none: the options below as given)" if c["recipe"] is None else _short(c["recipe"])

    rows = [
        ["seed", *cells(key("train.seed"))],
        ["preset", *cells(key("preset"))],
        ["variant", *cells(key("policy.variant"))],
        # (runs made before the config recorded the recipe's name hold only its options)
        ["recipe", *cells(recipe)],
        ["total steps (train.total_steps)", *cells(key("train.total_steps"))],
    ]

    def summary(k: str) -> Callable[..., Any]:
        return lambda _c, sm: (
            _short(sm.get(k, "(not in summary.json)")) if sm else "(no summary.json)"
        )

    rows += [[label, *cells(summary(k))] for label, k in _SUMMARY_ROWS]
    rows.append(["gatetrace version", *cells(key("gatetrace_version"))])
    rows.append(["env preset", *cells(key("env.preset"))])
    names = sorted({k for f in flat.values() if f is not None for k in f[0]})
    for prefix in ("env.overrides.", "ppo.", "train."):
        rows += [
            [k, *cells(key(k))]
            for k in names
            if k.startswith(prefix) and k not in ("train.seed", "train.total_steps")
        ]
    return rows


def _other_model(trace: Path, recorded: str | None, run: Path) -> str | None:
    """Why a trace file of a pipeline folder is not of the model its training run ``run``
    holds (the file a rollout of the run reads: ``model.safetensors``, else the newest
    checkpoint; the run trained again after the rollout), or None. A trace without a model
    checksum, or a run without a model, is not compared."""
    # (train.checkpoint.model_file's choice, without importing torch for it)
    ckpts = sorted(run.glob("checkpoints/ckpt_*.safetensors"))
    model = run / "model.safetensors" if (run / "model.safetensors").is_file() else None
    model = model or (ckpts[-1] if ckpts else None)
    if recorded is None or model is None or not model.is_file():
        return None
    held = sha256_file(model)
    if held == recorded:
        return None
    return (
        f"{trace.name} was recorded from another model (sha256 {recorded[:12]}) than "
        f"{run.name}'s training run holds ({model.name}, sha256 {held[:12]})"
    )


def _undefined_reason(v: Any) -> str:
    return v["undefined"] if isinstance(v, dict) and "undefined" in v else ""


def _setting(x: Any) -> str:
    """An analysis setting as a warning names it."""
    if x is None:
        return "none"
    if isinstance(x, list):
        return ",".join(map(str, x)) or "(none)"
    # (in full: with :g, α 0.05 and 0.05000001 read the same in the warning that they differ)
    return repr(x) if isinstance(x, float) else str(x)


def _trajectory_notes(x: dict[str, Any]) -> str:
    """The note of a per-trajectory statistic's row: the undefined trajectories' reasons and
    those of its mean or spread (an analysis of an earlier version holds only the latter)."""
    return " | ".join(x["notes"]) if "notes" in x else _reasons_of(x.values())


def _reasons_of(values: Any) -> str:
    """The distinct reasons of the undefined ones among ``values``, for a table's note column."""
    out: list[str] = []
    for v in values:
        why = _undefined_reason(v)
        if why and why not in out:
            out.append(why)
    return "; ".join(out)


def _summary(rep: Report, traces: dict[str, Traces], results: dict[str, Any]) -> None:
    """The report's opening findings, a paragraph per variant, each figure read from its
    analysis: outcomes, the largest mean shares, how many alignments hold at each step of the
    testing (p, p* allowing for autocorrelation, q* for the many tests) and which, and the
    categories that cannot be tested at all, with why."""
    rep.h(1, "Summary")
    for v, tr in traces.items():
        data = results[v][0]
        cfg = data["meta"]["config"]
        alpha = float(cfg["alpha"])
        oc = tr.outcomes()
        n_ok = sum(1 for o in oc.values() if o == "success")
        head = f"**{v}** ({counted(len(oc), 'trajectory', 'trajectories')}, {n_ok} successful)"
        if not _gated(tr):
            # (alone, or beside other ungated traces, it was still "the baseline of the
            # others' outcomes and rewards": of nothing in the report)
            gated = any(_gated(t) for w, t in traces.items() if w != v)
            rep.p(
                f"{head}: its gates are constant (no gating), so it has no priority trace to "
                "read; "
                + (
                    "it is the baseline of the others' outcomes and rewards."
                    if gated
                    else "the report holds no trace of gates that vary for it to be the "
                    "baseline of."
                )
            )
            continue
        names = list(tr.meta.groups.names)
        means = {c: x["mean"] for c, x in data["share_stats_pct"].items()
                 if isinstance(x.get("mean"), float)}  # fmt: skip
        top = sorted(means, key=lambda c: (-means[c], names.index(c)))[:2]
        text = [
            f"{head}. Largest mean {noun(len(top), 'share')}: "  # (one group: "shares: x")
            + ", ".join(f"{c} {means[c]:.1f} %" for c in top)
            + f" (1/K = {100.0 / len(names):.1f} %)."
        ]
        rows = data["alignment"]
        n_below = {
            key: sum(1 for r in rows if isinstance(r[key], float) and r[key] < alpha)
            for key in ("p", "p_eff", "q_eff")
        }
        held = [
            (x["n_discoveries_eff"], mode, c, x["n_trajectories"])
            for mode, cats in data["summary"].items()
            for c, x in cats.items()
            if x["n_discoveries_eff"]
        ]
        held.sort(key=lambda h: (-h[0], h[1] != "raw", names.index(h[2])))
        m = data["meta"]["fdr_family_size"]
        a = f"{alpha!r}"
        n_defined = sum(1 for r in rows if not r["undefined"])
        if not n_defined:  # (it read "Of its 0 defined alignments, 0 have p < 0.05, …")
            text.append("None of its alignments is defined, so none is tested.")
        else:
            text.append(
                f"Of its {counted(n_defined, 'defined alignment')}, "
                f"{n_below['p']} {'has' if n_below['p'] == 1 else 'have'} p < {a}, "
                f"{n_below['p_eff']} {'keeps' if n_below['p_eff'] == 1 else 'keep'} it allowing "
                f"for the autocorrelation (p* < {a}) and {n_below['q_eff']} once corrected for the "
                f"{counted(m, 'test')} at once (q* < {a}, {_FDR_NAMES[cfg.get('fdr', 'bh')]})"
                # (the count of the last: "in 1 of 1 trajectories" read so)
                + (": " + ", ".join(f"{c} ({mode}) in {n} of {t}" for n, mode, c, t in held)
                   + f" {noun(held[-1][3], 'trajectory', 'trajectories')}."
                   if held else ".")
            )  # fmt: skip
        cells = [(mode, c, x) for mode, cats in data["summary"].items() for c, x in cats.items()]
        pooled = [(mode, c, x) for mode, c, x in cells if isinstance(x["q_pooled"], float)]
        found = sorted(
            (h for h in pooled if h[2]["q_pooled"] < alpha),
            key=lambda h: (h[2]["q_pooled"], h[0] != "raw", names.index(h[1])),
        )
        # (a cell pooled from one trajectory is that flight's p* alone: nothing recurs in it;
        # with one trajectory in all, the summary said every relation "recurs from flight to
        # flight")
        alone = [h for h in found if h[2]["n_defined_eff"] < 2]
        # (the signed Stouffer test does not check that the flights agree: one strong flight
        # can carry it against weak ones of the other sign; a relation is said to recur with
        # one sign only where more than half of its pooled flights have the pooled sign)
        signs = {h[:2]: _pooled_sign_count(rows, *h) for h in found}
        few = [h for h in found if h not in alone and 2 * signs[h[:2]][0] <= signs[h[:2]][1]]
        if not found:
            recurs = "." if all(h[2]["n_defined_eff"] < 2 for h in pooled) else (
                ": none recurs from flight to flight."
            )  # fmt: skip
        elif not alone and not few:
            recurs = ": the relation recurs with one sign from flight to flight."
        elif len(alone) == len(found):
            recurs = (
                f": {'it rests' if len(found) == 1 else 'each rests'} on one trajectory's p* "
                "alone, so no relation is shown to recur from flight to flight."
            )
        elif not few:
            recurs = (
                ": where two or more trajectories are pooled, the relation recurs with one sign "
                "from flight to flight; one trajectory's p* alone shows no recurrence."
            )
        else:
            recur = [h for h in found if h not in alone and h not in few]
            parts = []
            if recur:
                parts.append(
                    ", ".join(f"{c} ({mode})" for mode, c, _ in recur)
                    + f" {'recurs' if len(recur) == 1 else 'recur'} with one sign from flight "
                    "to flight"
                )
            one = len(few) == 1
            parts.append(
                ", ".join(f"{c} ({mode})" for mode, c, _ in few)
                + f" {'has' if one else 'have'} the pooled sign in at most half of "
                + f"{'its' if one else 'their'} flights, so {'it is' if one else 'they are'} "
                "not shown to recur with one sign (a few strong flights can carry the pooled "
                "test)"
            )
            if alone:
                parts.append("one trajectory's p* alone shows no recurrence")
            recurs = ": " + "; ".join(parts) + "."
        if n_defined:
            text.append(
                "Pooled over the trajectories (signed Stouffer on their p*, "
                + (
                    "the one category and mode pooled"  # (it read "the 1 categories and modes")
                    if len(pooled) == 1
                    else "none of them defined"
                    if not pooled
                    else f"the {len(pooled)} categories and modes corrected at once"
                )
                + "), "
                + (
                    ", ".join(
                        f"{c} ({mode}, mean ρ {x['rho_mean']:+.2f}{_net(x)}"
                        + (
                            ", one trajectory"
                            if x["n_defined_eff"] < 2
                            else ", the pooled sign in {} of {} flights".format(*signs[(mode, c)])
                        )
                        + ")"
                        for mode, c, x in found
                    )
                    + f" {'holds' if len(found) == 1 else 'hold'} at q < {a}"
                    if found
                    else f"no alignment holds at q < {a}"
                )
                + recurs
            )
        pooled_net = [h for h in cells if isinstance(h[2]["q_pooled_net_time"], float)]
        found_net = sorted(
            (h for h in pooled_net if h[2]["q_pooled_net_time"] < alpha),
            key=lambda h: (h[2]["q_pooled_net_time"], h[0] != "raw", names.index(h[1])),
        )
        kept = {h[:2] for h in found_net}
        # the trajectories each pooled test net of time combines (those with a p* net of time)
        net_pooled = Counter(
            (r["mode"], r["category"]) for r in rows if isinstance(r["p_net_time"], float)
        )
        # what holds above but not net of time (in the order it holds above): tested and not
        # found, or not testable net of time at all (no trajectory with a p net of time)
        tested = {h[:2] for h in pooled_net}
        lost = [h[:2] for h in found if h[:2] not in kept and h[:2] in tested]
        untested_net = [h for h in found if h[:2] not in tested]
        cannot = (
            "; "
            + "; ".join(
                f"{c} ({mode}) cannot be tested net of time "
                f"({_undefined_reason(x['q_pooled_net_time']) or 'undefined'})"
                for mode, c, x in untested_net
            )
            if untested_net
            else ""
        )
        does_not = ", ".join(f"{c} ({mode})" for mode, c in lost) + (
            " does" if len(lost) == 1 else " do"
        )
        degree = cfg.get("trend_degree", 1)
        if n_defined:
            text.append(
                "Net of time (the same pooled test on ρ net of time, each series' "
                + ("trend" if degree == 1 else f"degree-{degree} trend in time")
                + " over the flight taken out), "
                + (
                    ", ".join(
                        f"{c} ({mode}{_net(x)}"
                        + (", one trajectory" if net_pooled[(mode, c)] < 2 else "")
                        + ")"
                        for mode, c, x in found_net
                    )
                    + f" {'holds' if len(found_net) == 1 else 'hold'} at q < {a}"
                    + (f"; {does_not} not, once the trend is taken out" if lost else "")
                    if found_net
                    else f"none holds at q < {a}"
                    + (
                        (
                            ": what holds above does not once the trend is taken out"
                            if not untested_net
                            else f": {does_not} not once the trend is taken out"
                        )
                        if lost
                        else ""
                    )
                )
                + cannot
                + "."
            )
        untested = []
        for c, x in data["summary"].get("raw", {}).items():
            if x["n_defined"] == 0:
                why = Counter(r["undefined"] for r in rows
                              if (r["category"], r["mode"]) == (c, "raw"))  # fmt: skip
                untested.append(
                    f"{c} ("
                    + "; ".join(f"{r}: {n} of {x['n_trajectories']}" for r, n in why.most_common())
                    + ")"
                )
        if untested:
            text.append("Not testable: " + ", ".join(untested) + ".")
        # a category testable on its raw observation but on no trajectory's one-second delta
        # (flights no longer than the delta's n + 2 steps): the summary said nothing of it
        raw_cells = data["summary"].get("raw", {})
        delta_untested: dict[str, list[str]] = {}
        for c, x in data["summary"].get("delta", {}).items():
            if x["n_defined"] == 0 and raw_cells.get(c, {}).get("n_defined", 0) > 0:
                why = Counter(r["undefined"] for r in rows
                              if (r["category"], r["mode"]) == (c, "delta"))  # fmt: skip
                key = "; ".join(f"{r}: {n} of {x['n_trajectories']}" for r, n in why.most_common())
                delta_untested.setdefault(key, []).append(c)
        if delta_untested:
            text.append(
                "Not testable on the one-second delta: "
                + ", ".join(f"{', '.join(cs)} ({key})" for key, cs in delta_untested.items())
                + "."
            )
        rep.p(" ".join(text))
    degrees = sorted({results[v][0]["meta"]["config"].get("trend_degree", 1) for v in traces})
    rep.p(
        "Each figure is from the tables below; the definitions of p, p*, q* and the pooled test "
        "are at the end. A relation that holds says that a share moves with its observation, "
        "not why (a share and an observation that both trend over every flight hold together "
        "whatever links them; the test net of time takes a trend in time out, "
        + (
            "though not one that rises and falls"
            if degrees == [1]
            else (
                f"a polynomial of degree {degrees[0]} in it, which takes out one that rises and "
                "falls too"
                if len(degrees) == 1
                else "of the degree each variant's sentence names (a line leaves in one that "
                "rises and falls)"
            )
        )
        + ") nor that the policy acts on it: the faithfulness sections test that where the "
        "policy is known."
    )


def _pooled_sign_count(rows: list[dict[str, Any]], mode: str, category: str,
                       cell: dict[str, Any]) -> tuple[int, int]:  # fmt: skip
    """(flights whose ρ has the sign of the pooled Z, flights pooled): the pooled test of a
    category and mode combines the trajectories with a p* (Table 5's n_defined_eff)."""
    pooled = [r["rho"] for r in rows
              if (r["mode"], r["category"]) == (mode, category)
              and isinstance(r["p_eff"], float) and isinstance(r["rho"], float)]  # fmt: skip
    z = cell.get("z_pooled")
    sign = np.sign(z) if isinstance(z, float) else np.sign(np.sum(np.sign(pooled)))
    return int(sum(1 for v in pooled if sign != 0 and np.sign(v) == sign)), len(pooled)


def _gated(tr: Traces) -> bool:
    """Whether the gates of ``tr`` vary (an ungated policy's are 1 on every step): a trace of
    one step cannot show it, and its gates are not said to be constant (no gating)."""
    return tr.n_rows < 2 or not np.all(np.ptp(tr.gates, axis=0) == 0)


def _net(x: dict[str, Any]) -> str:
    """ ", net of time ±0.00" for a Table 5 row whose mean ρ net of time is defined."""
    v = x.get("rho_net_time_mean")
    return f", net of time {v:+.2f}" if isinstance(v, float) else ", net of time undefined"


def _band_note(sect: str, row: dict[str, Any]) -> str:
    """A band-statistics row's note: its undefined values' reasons, and for the uplift the note
    of :func:`~gatetrace.analysis.stats.uplift_cv_note` (as the analysis' uplift_stats.csv)."""
    notes = [_reasons_of(row.values())]
    if sect == "uplift_stats_pct":
        notes.append(uplift_cv_note(row))
    return "; ".join(n for n in notes if n)


def _run_folder(run_dir: str | os.PathLike[str]) -> Path:
    """``run_dir`` as a path, refused with one error where it is a file or is not there."""
    run = Path(run_dir)
    if not run.is_dir():
        raise GatetraceError(
            f"run folder {run} is a file, not a folder"
            if run.exists()
            else f"run folder {run} does not exist"
        )
    return run


#: ``progress(done, total, what)``: the report's steps (each trace file's reading and analysis,
#: the training curves, each variant's figures), ``done`` of ``total`` finished and ``what``
#: the one under way (:func:`gatetrace._progress.step_bar` draws it)
Progress = Callable[[int, int, str], None]


def build_report(
    run_dir: str | os.PathLike[str],
    fig_dir: Path,
    config: AnalysisConfig | None = None,
    progress: Progress | None = None,
) -> Report:
    """Draw every figure into ``fig_dir`` and return the report's blocks (no documents written);
    ``progress`` is told of each step (:data:`Progress`)."""
    run = _run_folder(run_dir)
    trace_files = {p.stem: p for p in sorted((run / "traces").glob("*.parquet"))}
    if not trace_files:
        if (run / "config.json").is_file() and not (run / "train").is_dir():
            # (a training run's folder was told to "run gatetrace rollout first", which gives
            # it no traces/ folder, and refuses a run trained on an env of one's own)
            raise GatetraceError(
                f"{run} is a training run's folder (its config.json), not a pipeline folder "
                "(train/NAME/ beside traces/NAME.parquet, as gatetrace run and "
                "examples/own_env.py write them): record the run's traces (gatetrace rollout "
                f"{run} -o T.parquet, or rollout_env on an env of one's own) and give the trace "
                "files (gatetrace report T.parquet -o OUT)"
            )
        raise GatetraceError(
            f"run folder {run} holds no traces/<variant>.parquet; run gatetrace rollout first, "
            "or give trace files (gatetrace report T.parquet -o OUT)"
        )
    metric_files = {p.parent.name: p for p in sorted((run / "train").glob("*/metrics.csv"))}
    return _build(
        run.name, trace_files, metric_files, run / "analysis", fig_dir, config, run / "train",
        run / "explain", progress, _pipeline_record(run),
    )  # fmt: skip


def _training_figure(
    rep: Report, metrics: dict[str, dict[str, np.ndarray]], number: int, column: str,
    what: str, title: str, path: Path,
) -> None:  # fmt: skip
    """Figure ``number`` (3 or 4) of ``column`` against the training steps, its caption naming
    the runs whose metrics hold no value of it (in a run whose summary periods all ended no
    episode, no row has a cumulative reward), or a sentence in its place where none does (it
    was drawn empty, without a word)."""
    empty = [
        v for v, m in metrics.items()
        if not np.any(np.isfinite(m["step"]) & np.isfinite(m[column]))
    ]  # fmt: skip
    if len(empty) == len(metrics):
        rep.p(
            f"Figure {number} ({what}) is not drawn: no row of the training metrics "
            f"(train/<variant>/metrics.csv) holds a value of {column}"
            + (" (no episode ended in any summary period)" if number == 3 else "")
            + "."
        )
        return
    F.training_curves(metrics, column, what, title, path)
    one = len(empty) == 1
    rep.fig(  # (as Figure 3's: Figure 4's did not say which line is which)
        f"Figure {number}. {title} (thin: per summary period; thick: moving mean)"
        + (
            f"; no line of {', '.join(empty)}: {'its' if one else 'their'} metrics.csv "
            f"{'holds' if one else 'hold'} no value of {column}"
            if empty
            else ""
        )
        + ".",
        f"figures/{path.name}",
    )


def _pipeline_record(run: Path) -> str | None:
    """The sentence of the report of a pipeline folder ``run`` that says what its record
    (``pipeline.json``) holds: the budget and what it does (the quick budget starts from the
    shipped pretrained runs), the seed and any env settings; None where there is no record, or
    one that does not read. It describes the budget, not the runs, which it does not check (a
    quick folder keeps a finished run that is no copy). The report did not say with what budget
    the folder was made."""
    from gatetrace.pipeline import BUDGETS, recorded_state, setting_text

    try:
        have = recorded_state(run)
    except GatetraceError:
        return None
    if have is None:
        return None
    budget = BUDGETS.get(have["budget"])
    how = (
        " (which starts from the pretrained runs shipped with gatetrace)"
        if budget is not None and budget.pretrained
        else " (which trains its runs in the folder)"
        if budget is not None
        else ""
    )
    env = f", env settings {setting_text(have['env'])}" if have.get("env") else ""
    return (
        f"The pipeline folder's record (pipeline.json): budget {setting_text(have['budget'])}"
        f"{how}, seed {setting_text(have['seed'])}{env}."
    )


def trace_labels(paths: Sequence[str | os.PathLike[str]]) -> dict[str, Path]:
    """Trace files by the label the report gives them (the file name without ``.parquet``);
    files that are missing, folders, given twice, or of the same name are refused."""
    out: dict[str, Path] = {}
    seen: set[Path] = set()
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    if not paths:
        raise GatetraceError("no trace file given")
    for p in map(Path, paths):
        if p.is_dir():
            raise GatetraceError(
                f"{p} is a folder; give a pipeline folder alone, or trace files (.parquet)"
            )
        if not p.is_file():
            raise GatetraceError(f"trace file {p} does not exist")
        # (``a.parquet`` and ``./a.parquet`` were "two trace files have the name 'a'")
        if p.resolve() in seen:
            raise GatetraceError(f"{p} is given twice; give each trace file once")
        seen.add(p.resolve())
        if p.stem in out:
            raise GatetraceError(
                f"two trace files have the name {p.stem!r} ({out[p.stem]} and {p}); the report "
                "labels them by name, so give them distinct names"
            )
        out[p.stem] = p
    return out


def _build(
    title: str, trace_files: dict[str, Path], metric_files: dict[str, Path] | None,
    analysis_root: Path, fig_dir: Path, config: AnalysisConfig | None,
    train_root: Path | None = None, explain_root: Path | None = None,
    progress: Progress | None = None, record: str | None = None,
) -> Report:  # fmt: skip
    """The report of ``trace_files`` (label → file), with the training curves of
    ``metric_files`` (label → metrics.csv; None: trace files outside a pipeline folder), each
    analysis kept in ``analysis_root/label`` and the training provenance of
    ``train_root/label`` (config.json, summary.json; None: not known) and the faithfulness
    results of ``explain_root/label`` (None: trace files, whose policy is not known);
    ``progress`` is told of each step (:data:`Progress`); ``record``: the sentence on the
    pipeline folder's record (:func:`_pipeline_record`), said at the top."""
    in_folder = metric_files is not None
    metric_files = metric_files or {}
    steps = 2 * len(trace_files) + (1 if metric_files else 0)
    done = 0

    def step(what: str) -> None:  # (the step ``what`` begins, the one before it finished)
        nonlocal done
        if progress is not None:
            progress(done, steps, what)
        done += 1

    rep = Report(f"gatetrace report: {title}")
    # (no clock time: the same inputs give the same report, byte for byte)
    runs, files = len(metric_files), len(trace_files)
    rep.p(
        f"Made by gatetrace {__version__} from {runs} training run{'' if runs == 1 else 's'} "
        f"and {files} trace file{'' if files == 1 else 's'}."
        + (f" {record}" if record else "")
        + " Definitions are at the end."
    )

    # Metadata
    traces, results, shas = {}, {}, {}
    stale: dict[str, str] = {}  # variant → why its traces are not of its training run's model
    for v in _order(list(trace_files)):
        step(f"reading {v}")
        # (one read: the checksum is of the bytes analysed, even if the file is replaced now)
        tr, sha = read_traces_sha256(trace_files[v])
        try:  # the map's buildings and wind (a file from elsewhere may hold broken ones)
            tr.meta.extra = checked_extra(tr.meta.extra)
        except GatetraceError as exc:
            raise GatetraceError(f"trace file {trace_files[v]}: {exc}") from None
        if v in metric_files:  # its training curves beside it: are they of its model?
            why = _other_model(trace_files[v], tr.meta.model_sha256, metric_files[v].parent)
            if why is not None:
                stale[v] = why
        adir = analysis_root / v
        # missing, unfinished, of another trace, or (config given) of other settings: made
        # again; checked and read holding the folder's lock (another report of the folder, of
        # other settings or a replaced trace file, wrote its own between them, which was read)
        if progress is not None and not results_are_of(adir, sha, config):
            progress(done - 1, steps, f"analysing {v}")
        traces[v], shas[v] = tr, sha
        try:
            results[v] = current_results(adir, tr, sha, config)
        except GatetraceError as exc:
            if str(exc).startswith(str(adir)):  # (a kept results file's error: names it)
                raise
            # (the analysis's: of several files, which one lacks the config's example
            # trajectory or delta group was not said)
            raise GatetraceError(f"trace file {trace_files[v]}: {exc}") from None
    _summary(rep, traces, results)
    rep.h(1, "Run metadata")
    rows = []
    for v, tr in traces.items():
        m = tr.meta
        oc = tr.outcomes()
        n_ok = sum(1 for o in oc.values() if o == "success")
        rows.append(
            [
                v,
                m.variant,
                len(oc),
                f"{n_ok}/{len(oc)}",
                # (rounded to 0.1 first, a mean of 12.667 steps printed 12.700)
                float(np.mean([s.stop - s.start for s in tr.slices().values()])),
                m.dt_s,
                m.steps_per_second,
                m.seed,
                (m.model_sha256 or "–")[:12],  # (traces of a policy from no file record none)
                m.package_version,
                shas[v][:12],
                results[v][0]["meta"].get("package_version", ""),  # (a kept analysis's own)
            ]
        )
    rep.table(
        "Table 1. Trace files",
        [
            "trace",
            "variant",
            "trajectories",
            "successes",
            "mean steps per trajectory",
            "Δt (s)",
            "steps per second",
            "seed",
            "model sha256",
            "package",
            "trace sha256",
            "analysed by",
        ],
        rows,
    )
    for v, why in stale.items():
        rep.p(
            f"Warning: {why}; the training curves and convergence of {v} are not of the "
            "policy whose traces are analysed here (run gatetrace rollout again, or gatetrace "
            "run, which records the traces of a changed model again)."
        )
    # analyses kept as they are may be of other settings: their Tables 5–6 side by side
    # would read as comparable (the example trajectory changes only the figures)
    settings = {
        v: {k: x for k, x in data["meta"]["config"].items() if k != "example_trajectory"}
        for v, (data, _) in results.items()
    }
    differ = [
        k
        for k in sorted({k for c in settings.values() for k in c})
        if len({json.dumps(c.get(k), sort_keys=True) for c in settings.values()}) > 1
    ]
    if differ:
        parts = [
            f"{k}: " + ", ".join(f"{v} {_setting(c.get(k))}" for v, c in settings.items())
            for k in differ
        ]
        rep.p(
            "Warning: the analyses were not made with the same settings ("
            + "; ".join(parts)
            + "), so their Tables 5–6 are not comparable between the trace files; analyse "
            "them with the same options (gatetrace analyze), or pass write_report one config."
        )
    first = next(iter(traces.values()))

    def group_rows(tr: Any) -> list[list[Any]]:
        return [
            [
                g.name,
                f"{g.start}–{g.stop - 1}" if g.size > 1 else str(g.start),
                g.size,
                "Euclidean norm" if g.size > 1 else "value",
            ]
            for g in tr.meta.groups
        ]

    header = ["category", "observation indices", "size", "series used for alignment"]
    if all(tr.meta.groups.to_dict() == first.meta.groups.to_dict() for tr in traces.values()):
        rep.table("Table 2. Observation groups (the categories)", header, group_rows(first))
    else:  # trace files of other envs or groupings: each its own (the first's misled)
        rep.table(
            "Table 2. Observation groups (the categories) of each trace file (they differ)",
            ["trace", *header],
            [[v, *row] for v, tr in traces.items() for row in group_rows(tr)],
        )
    # every file's settings: those that differ get a column per file (the first's alone misled)
    flat = {v: dict(_flatten(tr.meta.config)) for v, tr in traces.items()}
    keys = sorted({k for f in flat.values() for k in f})
    ref = flat[next(iter(flat))]
    differ = [k for k in keys if any(k not in f or f[k] != ref.get(k) for f in flat.values())]
    same_rows = [[k, _short(ref[k])] for k in keys if k not in differ]
    if len(flat) == 1:
        if same_rows:
            rep.table("Table 3. Run configuration", ["setting", "value"], same_rows)
    else:
        if same_rows:
            rep.table(
                "Table 3. Run configuration (the same in every trace file)",
                ["setting", "value"],
                same_rows,
            )
        if differ:
            rep.table(
                "Table 3b. Run configuration that differs between the trace files",
                ["setting", *flat],
                [[k, *(_short(f[k]) if k in f else "(not set)" for f in flat.values())]
                 for k in differ],
            )  # fmt: skip
        # the variants' own settings differ by design (a gatetrace policy's, and an SB3
        # model's extractor and algorithm); any other difference is a confound
        other = [k for k in differ if k != "model" and not k.startswith(POLICY_OWN)]
        if other:
            rep.p(
                "The trace files were not flown with the same settings ("
                + ", ".join(other)
                + "): the differences between their tables are not the policies' alone."
            )

    # Training
    rep.h(1, "Training")
    if metric_files:
        step("training curves")
        metrics = {v: F.read_metrics(metric_files[v]) for v in _order(list(metric_files))}
        for number, column, what, title, fname in (
            (3, "Environment/Cumulative Reward", "cumulative episode reward",
             "Cumulative reward during training", "fig03_reward.png"),
            (4, "Losses/Value Loss", "value loss", "Value loss during training",
             "fig04_value_loss.png"),
        ):  # fmt: skip
            _training_figure(rep, metrics, number, column, what, title, fig_dir / fname)
        rows = []
        exact = []
        for v, m in metrics.items():
            ep, _ = _convergence(m)
            rolling = _rolling_first(m)
            own = _summary_episodes(metric_files[v].parent / "summary.json")
            exact.append(own is not None)
            if own is not None:  # the run's own figures, per episode rather than per row
                ep, rolling = own
            elif AT_REACH in m:  # (a curriculum: Success/Cumulative Rate counts every reach's
                ep = None  # episodes, and no column counts those begun at the full reach alone)
            n_ep = m.get("episodes", np.array([np.nan]))[-1]
            rows.append(
                [
                    v,
                    int(m["step"][-1]) if m["step"].size else None,
                    int(n_ep) if np.isfinite(n_ep) else "not in metrics.csv",
                    int(ep)
                    if ep is not None
                    else "not in metrics.csv"
                    if own is None and AT_REACH in m  # (its cumulative rate: every reach's)
                    else _unreached(m, own, "Success/Cumulative Rate"),
                    int(rolling) if rolling is not None else _unreached(m, own, _rolling_column(m)),
                    # (a NaN read "undefined" without why, a rate not there was blank)
                    _final(m, "Success/Cumulative Rate", "no episode had ended by the last row"),
                    _final(
                        m,
                        "Environment/Cumulative Reward",
                        "no episode ended in the last summary period",
                    ),
                    _final(m, "Losses/Value Loss", "empty in the last row"),
                ]
            )
        if all(exact):
            basis = "per episode, from each run's summary.json"
        elif any(exact):
            basis = (
                "per episode from the run's summary.json where it has one, else at the metrics rows"
            )
        else:
            basis = "at the metrics rows"
        if any(not e and AT_REACH in m for e, m in zip(exact, metrics.values(), strict=True)):
            basis += (
                "; at the metrics rows of a run with a start curriculum, the rolling window of "
                f"the episodes begun at the full reach, {AT_REACH}, and no criterion episode: "
                "its Success/Cumulative Rate counts the episodes begun at lower reaches too"
            )
        rep.table(
            "Table 4. Convergence (the paper's criterion: the cumulative success rate stays "
            "above 95 % from the episode shown on; and the first episode at 95 % success "
            f"over the rolling window; {basis})",
            [
                "variant",
                "env steps trained",
                "episodes",
                "converged at episode",
                "95 % rolling first at episode",
                "final cumulative success rate",
                "final reward",
                "final value loss",
            ],
            rows,
        )
    else:
        rep.p(
            "No training metrics (train/<variant>/metrics.csv) in this folder, so Figures 3–4 "
            "are not drawn."
            if in_folder
            else "A report of trace files has no training metrics, so Figures 3–4 are not drawn "
            "(the report of a pipeline folder draws them from train/<variant>/metrics.csv)."
        )

    # the training run of each trace file: its seed, preset, recipe, PPO settings and steps
    if train_root is None:
        rep.p(
            "A report of trace files has no training provenance (the seed, preset, recipe, PPO "
            "settings and steps of the run that made the traces): trace files do not name "
            "their training run; the report of a pipeline folder reads them from "
            "train/<variant>/config.json and summary.json."
        )
    else:
        records = {v: _run_record(train_root / v) for v in traces}
        rep.table(
            "Table 4b. Training provenance of each trace file's variant (train/<variant>/"
            "config.json and summary.json)",
            ["setting", *records],
            _provenance_rows(records),
        )
        missing = [v for v, r in records.items() if r is None]
        if missing:
            rep.p(
                "Training provenance not known for "
                + ", ".join(f"{v}: train/{v}/config.json does not exist" for v in missing)
                + " (a run trained elsewhere, or its folder copied without it)."
            )
        for v in stale:
            rep.p(
                f"Note: the trace file of {v} is not of the model its training run holds "
                "(the warning under Table 1), so its row in Table 4b may not be the run that "
                "made its traces."
            )

    # Per variant: trajectories, priorities, correlation, alignment
    for v, tr in traces.items():
        step(f"figures of {v}")
        data, ex = results[v]
        names = tuple(tr.meta.groups.names)
        rep.h(1, f"Variant: {v}")
        if np.isfinite(tr.position[:, :2]).any():
            path, shows = F.trajectory_map(
                tr,
                fig_dir / f"fig05_map_{v}.png",
                f"{v}: "
                + counted(len(tr.slices()), "inference trajectory", "inference trajectories"),
            )
            rep.fig(
                f"Figure 5 ({v}). Inference trajectories seen from above; shows {shows}.",
                f"figures/{path.name}",
            )
        else:  # e.g. traces of another env (gatetrace.trace.env_rollout)
            rep.p(f"Figure 5 ({v}) is not drawn: the trace holds no positions.")
        ex_id = int(data["meta"]["example_trajectory"])
        s = tr.slices()[ex_id]
        # the example's outcome where it is not a success (the default example is the first
        # successful trajectory; where none succeeded it is the first, a failed flight, which
        # the captions did not say)
        ex_oc = str(tr.outcome[s.start])
        ex_what = f"trajectory {ex_id}" + (
            ""
            if ex_oc == "success"
            else f" ({ex_oc}; no trajectory of {v} succeeded)"
            if data["meta"]["config"].get("example_trajectory") is None
            else f" ({ex_oc})"
        )
        t = tr.time_s[s]
        gated = _gated(tr)
        rep.h(2, "Priority bands")
        if gated and s.stop - s.start < 2:  # (one point draws no line: a blank figure)
            rep.p(
                f"Figures 6–7 are not drawn for {v}: its example trajectory {ex_id} has one "
                "step, so there is no share or uplift over time to draw."
            )
        elif gated:
            F.share_figure(
                t,
                tr.shares[s] * 100,
                names,
                f"{v}, trajectory {ex_id}: share of gate mass per category (dotted: 1/K)",
                fig_dir / f"fig06_share_{v}.png",
            )
            rep.fig(
                f"Figure 6 ({v}). Share p_t,k = g/(Σg+ε) of each category over {ex_what}.",
                f"figures/fig06_share_{v}.png",
            )
            F.uplift_figure(
                t,
                uplift(tr.gates[s]),
                names,
                f"{v}, trajectory {ex_id}: uplift over the 0.5 baseline",
                fig_dir / f"fig07_uplift_{v}.png",
            )
            rep.fig(
                f"Figure 7 ({v}). Uplift (g − 0.5)/0.5 × 100 % of each category over {ex_what}.",
                f"figures/fig07_uplift_{v}.png",
            )
        else:
            rep.p(
                f"The gates of {v} are constant (no gating), so its share and uplift are flat "
                "and not drawn."
            )
        keys = ["mean", "std", "cv_pct", "min", "max", "range"]
        for label, sect in (("share (%)", "share_stats_pct"), ("uplift (%)", "uplift_stats_pct")):
            rep.table(
                f"Band statistics of the {label}, all steps of all trajectories ({v})",
                [
                    "category",
                    "mean (%)",
                    "std (%)",
                    "CV (%)",
                    "min (%)",
                    "max (%)",
                    "range (%)",
                    "note",
                ],
                [
                    [c, *[data[sect][c][k] for k in keys], _band_note(sect, data[sect][c])]
                    for c in names
                    if c in data[sect]
                ],
            )
        rep.h(2, "Gate correlation structure")
        corr = data["correlation"]
        # (gates of too few steps have no rank correlation at all: no heatmap)
        some = any(x is not None for i, r in enumerate(corr["spearman"]) for j, x in enumerate(r)
                   if i != j)  # fmt: skip
        if gated and some:
            F.correlation_figure(
                corr,
                f"{v}: Spearman correlation of raw gates across time (steps of all "
                "trajectories pooled)",
                fig_dir / f"fig08_correlation_{v}.png",
            )
            rep.fig(
                f"Figure 8 ({v}). Spearman matrices of the raw gates (left) and with the "
                "common mode "
                "removed (right).",
                f"figures/fig08_correlation_{v}.png",
            )
        elif gated:
            rep.p(
                f"Figure 8 is not drawn for {v}: no rank correlation of its gates is defined "
                f"({_undefined_reason(corr['mac'])})."
            )
        else:
            rep.p(
                f"Figure 8 is not drawn for {v}: its gates are constant, so no rank "
                "correlation is defined."
            )
        rep.table(
            f"Correlation summary ({v}, steps of all trajectories pooled)",
            ["statistic", "value", "note"],
            [
                [k, corr[k], _undefined_reason(corr[k]) or left_out_note(corr.get("left_out", ()))]
                for k in ("mac", "di", "pc1_ratio", "residual_mac", "residual_di")
            ],
        )
        pts = corr.get("per_trajectory_summary")
        if pts:
            rep.table(
                f"Correlation statistics per trajectory ({v}): mean and spread over trajectories",
                ["statistic", "mean", "std", "trajectories defined", "note"],
                [
                    [k, x["mean"], x["std"], x["n_defined"], _trajectory_notes(x)]
                    for k, x in pts.items()
                ],
            )
        rep.table(
            f"CAIR per pair ({v}; active = above the gate's own median)",
            ["category", *names],
            [[n, *row] for n, row in zip(names, corr["cair"], strict=True)],
        )
        for note in corr.get("notes", []):
            rep.p(f"Note: {note}.")
        rep.h(2, "Alignment of priority with observation")
        delta_of = data["meta"]["config"].get("delta_of", "vector")
        rep.p(
            f"DTW: {data['meta']['dtw_definition']}. Spearman ρ at matched steps. Delta: "
            + (
                "‖o_t − o_(t−n)‖ of the group's observation"
                if delta_of == "vector"
                else "|x_t − x_(t−n)| of the alignment series (a vector group's norm)"
            )
            + f" with n = {counted(data['meta']['delta_lag_steps'], 'step')} (one second). DTW "
            "distances are in standard deviations (σ) of the z-normalized series."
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
            "p_pooled",
            "q_pooled",
            "q_pooled_net_time",
            "n_defined",
        ]
        alpha = data["meta"]["config"]["alpha"]
        fdr = _FDR_NAMES[data["meta"]["config"].get("fdr", "bh")]
        d = data["meta"]["config"].get("trend_degree", 1)
        degree = "" if d == 1 else f" (degree {d})"  # (of the trend taken out, where not a line)
        for mode in ("raw", "delta"):
            summ = data["summary"].get(mode, {})
            if not summ:
                continue
            rep.table(
                f"Table 5{'a' if mode == 'raw' else 'b'} ({v}). DTW and Spearman per category, "
                f"{mode} observation, "
                f"over {counted(data['meta']['n_trajectories'], 'trajectory', 'trajectories')}"
                " (paper Table 3)",
                [
                    "category",
                    "DTW mean (σ)",
                    "DTW std (σ)",
                    "ρ mean",
                    "ρ std",
                    f"ρ net of time{degree}, mean",
                    "median p",
                    f"p < {float(alpha)!r}",  # (α as counted: :g put 0.05000001 at 0.05)
                    "median p* (autocorrelation)",
                    f"p* < {float(alpha)!r}",
                    f"q* < {float(alpha)!r} ({fdr}, {_tests(data['meta']['fdr_family_size'])})",
                    "pooled p* (signed Stouffer over trajectories)",
                    "pooled q*",
                    f"pooled q* net of time{degree}",
                    "defined",
                    "why undefined",
                ],
                [
                    [c, *[_p_cell(x[k], alpha) if k.startswith(("p_", "q_")) else x[k]
                          for k in skeys],
                     " | ".join(x["notes"])]
                    for c, x in summ.items()
                ],
            )  # fmt: skip
        if data["meta"]["config"].get("delta_categories") == []:  # (tables left out silently)
            rep.p(
                f"No one-second delta analysis for {v}: the analysis was made with no delta "
                "categories, so Tables 5b and 6 are not shown."
            )
        if data["delta_change"]:
            dk = list(DELTA_CHANGE_KEYS)
            # (the paper's figures are of its drone's groups: an own env's traces were
            # captioned with them, whatever their groups)
            paper = (
                " (paper: DTW −39 % wind, −19 % distance)"
                if tr.meta.groups.names == URBAN_DRONE_GROUPS.names
                else ""
            )
            rep.table(
                f"Table 6 ({v}). Change from raw to one-second delta observation{paper}",
                [
                    "category",
                    "trajectories",
                    "DTW raw (σ)",
                    "DTW delta (σ)",
                    "ΔDTW (%)",
                    "ρ raw",
                    "ρ delta",
                    "Δρ (delta − raw)",
                    "Δ|ρ| (|ρ delta| − |ρ raw|)",
                    "Δ|ρ| (% of |ρ raw|)",
                    "note",
                ],
                [
                    [c, *[x[k] for k in dk],
                     "; ".join(n for n in (_reasons_of(x.values()), sign_change_note(x)) if n)]
                    for c, x in data["delta_change"].items()
                ],
            )  # fmt: skip
            rep.p(
                "Δ|ρ| is the change of the association's strength whatever its sign: positive "
                "when the delta observation's ρ is further from 0 than the raw one's, negative "
                "when nearer (ρ −0.50 → −0.15 is Δρ +0.35 but Δ|ρ| −0.35, −70 %); a note marks "
                "a ρ whose sign changes. Δ|ρ| % is undefined where |mean ρ raw| is below "
                f"{ABS_RHO_PCT_MIN} (a "
                "share of so weak an association, +0.001 → +0.155 read +15,400 %, says how "
                "near ρ raw is to 0). Means over the trajectories where both are defined."
            )
        rows_by = {
            (r["category"], r["mode"]): r for r in data["alignment"] if r["trajectory"] == ex_id
        }
        for mode in ("raw", "delta"):
            for c in names:
                r = rows_by.get((c, mode))
                if r is None:
                    continue
                if r["undefined"]:
                    rep.p(f"Alignment figure for {c} ({mode}) not drawn: {r['undefined']}.")
                    continue
                fname = f"fig_align_{v}_{c}_{mode}.png"
                # (trace files a and a_b with the categories b_c and c: both variants' figure
                # was fig_align_a_b_c_raw.png, and the second was drawn over the first)
                n = 2
                while f"figures/{fname}" in rep.figures:
                    fname, n = f"fig_align_{v}_{c}_{mode}_{n}.png", n + 1
                if progress is not None:  # (a second or so each, most of a variant's figures)
                    progress(done - 1, steps, f"figures of {v}: alignment of {c} ({mode})")
                F.alignment_figure(
                    ex,
                    r,
                    c,
                    mode,
                    tr.meta.dt_s,
                    f"{v}, trajectory {ex_id}: priority of {c} vs its {mode} observation",
                    fig_dir / fname,
                    cost=data["meta"]["config"]["cost"],
                    group_size=tr.meta.groups[c].size,
                    delta_of=delta_of,
                    alpha=alpha,
                )
                rep.fig(
                    f"Alignment ({v}, {c}, {mode}, {ex_what}): (A) priority and observation, "
                    "(B) z-normalized with DTW distance, (C) Spearman scatter with ρ, p, N and, "
                    "where defined, p*, N* (autocorrelation) and q*, "
                    "(D) DTW cost matrix with warping path.",
                    f"figures/{fname}",
                )
        if explain_root is not None:
            _faithfulness(rep, v, explain_root / v, shas[v], fig_dir, traces[v])

    if progress is not None:
        progress(done, steps, "done")
    rep.h(1, "Definitions")
    for line in (
        "Share p_t,k = g_t,k / (Σ_j g_t,j + ε), ε = the policy's gate_eps; "
        "uplift u_t,k = (g_t,k − 0.5)/0.5 × 100 %; CV = std/|mean| × 100 % (population std). "
        "The uplift's zero is the 0.5 baseline, not a zero of the gate, so its CV grows without "
        "bound as the mean nears 0.5 whatever the spread: a row whose |mean| is below its std "
        "says so in its note.",
        "Spearman matrix on raw gates across time; MAC = mean |ρ_ij| over i < j; DI = 1 − MAC; "
        "PC1 ratio = largest eigenvalue / trace "
        "of the gates' Pearson correlation matrix; CAIR_ij = P(exactly one active)/P(at least "
        "one active), active = above own median; "
        "residualized: z-scored gates with the first principal component removed.",
        "Alignment series: the category's share p_t,k against its observation (value for a 1-D "
        "group, Euclidean norm otherwise). "
        "Table 5 means and standard deviations (ddof = 1) run over trajectories where the "
        "statistic is defined; "
        "'undefined' says why (constant or too short series, NaN, a single trajectory for a "
        "spread).",
        f"Spearman p, two-sided: for N ≤ {EXACT_P_MAX_N} samples the exact permutation p over "
        "all N! orderings "
        "(of 3 samples no p is below 1/3, whatever ρ), above that Student's t with N − 2 "
        "degrees of freedom, and at |ρ| = 1 the exact chance of so perfect an ordering, "
        "2·Π tᵢ!/N! (tᵢ the tie sizes; Π tᵢ!/N! where they do not read the same reversed, "
        "so that only one sign can be perfect); a p below the smallest normal double, which would "
        "underflow to 0, is that bound and reads '≤ 2.2e-308'. Table 6: Δρ = ρ delta − "
        "ρ raw; Δ|ρ| = |ρ delta| − |ρ raw|, the change of the association's strength "
        "whatever its sign.",
        # (a reader took the count of p < α for a test at level α)
        "Both p's take the N steps of a trajectory as independent samples; consecutive steps "
        "are not (a share and an observation drift slowly), so there are fewer independent "
        "samples than N and p is mostly smaller than a test allowing for that gives: read "
        "'median p' and the count of p < α as descriptive. p* allows for the autocorrelation: "
        "Bartlett's effective number of independent pairs on the two series' ranks, 1/N* = "
        "1/N + (2/N) Σ_{j ≤ N/5} ((N − j)/N) r_x(j) r_y(j) (r the sample autocorrelation at "
        "lag j; N* ≤ N, as Pyper and Peterman 1998), and p* = max(p, Student's t p on N* − 2 "
        "degrees of freedom; at |ρ| = 1, 2/Γ(N* + 1)). A count of p* < α is per trajectory: "
        "of many tests some pass by chance. q* corrects for that: the p* of all the analysis' "
        "alignments (every trajectory, category and mode: the family whose size Table 5 "
        "names) turned into false-discovery-rate q-values, Benjamini–Hochberg's by default "
        "(q_(i) = min over j ≥ i of m·p*_(j)/j; valid for independent or positively dependent "
        "tests) or Benjamini–Yekutieli's (times Σ_{k ≤ m} 1/k; any dependence). Taking every "
        "q* < α as a finding keeps the expected share of false findings among them at most α. "
        "Pooled p*: the trajectories' p* of a category and mode combined by Stouffer's method "
        "on signed z (z_i = sign(ρ_i) Φ⁻¹(1 − p*_i/2), Z = Σ z_i/√n, p = 2Φ(−|Z|); valid as "
        "the trajectories are separate episodes), so that a relation of one sign in every "
        "flight pools to a small p and opposite signs cancel, though one strong flight can "
        "carry it against weaker ones of the other sign (the summary counts the flights of "
        "the pooled sign, and says a relation recurs only where more than half have it); "
        "pooled q*: those p corrected "
        "for all the categories and modes at once, by the same method as q*. ρ net of time: "
        "the partial rank correlation of share and observation given the step, (ρ_xy − ρ_xt "
        "ρ_yt)/√((1 − ρ_xt²)(1 − ρ_yt²)), what is left of ρ once each series' trend over the "
        "flight is taken out (undefined where a series is monotone in time, or with a degree "
        "d > 1 below, on a polynomial of that degree in it); its p* is that "
        "of the correlation of the two series' rank residuals after a line in the rank of "
        "time, as p* above but on N − 3 and N* − 3 degrees of freedom (N* of the residuals; "
        "at |ρ| = 1, 2/Γ(N*)), pooled and corrected as p* is (pooled q* net of time); an "
        "analysis made with a trend degree d > 1 (`--trend-degree`) takes out a polynomial "
        "of degree d in the rank of time instead of the line, and costs d degrees of freedom.",
    ):
        rep.p(line)
    return rep


#: The folders of a pipeline folder that the report reads (and writes the analyses into).
RUN_INPUTS = ("traces", "analysis", "train", "explain")

#: The entries of a report folder.
REPORT_ENTRIES = frozenset({"report.html", "report.md", "figures"})


def _is_report_dir(path: Path) -> bool:
    """Whether ``path`` is a folder holding nothing but a report's files: its ``report.html``
    (as a report writes it, ``<title>gatetrace report: …`` in its head), or where that is gone
    its ``report.md`` (``# gatetrace report: …`` first), beside its other entries; or an empty
    folder, which holds nothing to lose. Without the HTML, or empty, it was refused as "more
    than an earlier report", and no report could be written there again; any file named
    report.html was taken for one, and a folder of one's own HTML page replaced."""
    if not path.is_dir():
        return False
    names = {p.name for p in path.iterdir()}
    if not names <= REPORT_ENTRIES:
        return False
    if not names:
        return True
    if "report.html" in names:
        return _starts_as(path / "report.html", b"<title>gatetrace report:", 200)
    return _starts_as(path / "report.md", b"# gatetrace report:", 0)


def _starts_as(file: Path, mark: bytes, within: int) -> bool:
    """Whether ``file`` is a regular file holding ``mark`` within its first ``within`` bytes
    past the mark's length (0: at its start)."""
    if not file.is_file():  # (a FIFO of that name blocked the open below)
        return False
    try:
        with file.open("rb") as f:
            return mark in f.read(len(mark) + within)
    except OSError:
        return False


#: the prefixes of a trace file's settings that are its policy's own (``policy.*`` of a gatetrace
#: policy, ``extractor.*`` and ``sb3.*`` of a Stable-Baselines3 model's, docs/policy.md)
POLICY_OWN = ("policy.", "extractor.", "sb3.")


def _explain_command(run: Path, v: str) -> str:
    """The command that makes the faithfulness check of ``v`` in the folder ``run``, to be run
    in the folder that holds ``run`` (named by its name alone, so that the report does not
    depend on where the folder lies): the pipeline's explain stage for a variant of a pipeline
    folder (its ``pipeline.json``), else ``gatetrace explain`` of the run and the trace file (a
    folder laid out as a pipeline's by one's own script, whose names ``gatetrace run``
    refuses)."""
    from gatetrace.pipeline import VARIANTS

    name = Path(run.resolve().name)
    if v in VARIANTS and (run / "pipeline.json").is_file():
        return f"gatetrace run --out {shlex.quote(str(name))} --stage explain --variant {v}"
    train, trace, out = (shlex.quote(str(p)) for p in (
        name / "train" / v, name / "traces" / f"{v}.parquet", name / "explain" / v))  # fmt: skip
    return f"gatetrace explain {train} {trace} --out {out}"


def _faithfulness(
    rep: Report, v: str, folder: Path, trace_sha: str, fig_dir: Path, tr: Traces
) -> None:
    """The faithfulness section of variant ``v`` from ``folder`` (``explain/<v>/``), if it
    holds a result of this trace file (docs/explain.md); ``tr``, its traces, gives the count
    of joint actions (the product of its heads' choices)."""
    rep.h(2, "Faithfulness of the gates")
    run = folder.parent.parent
    where = f"run in the folder that holds {run.resolve().name}/"
    again = f"`{_explain_command(run, v)}` ({where})"
    if not (folder / "explain.json").is_file():
        rep.p(
            f"No faithfulness check of {v} in this folder (explain/{v}/explain.json): "
            f"{again} makes one (group ablation and integrated gradients of the recorded "
            "actions, ranked against the gates)."
        )
        return
    from gatetrace.explain.run import EXPLAIN_VERSION, load_explanation

    data = load_explanation(folder)
    if data["meta"]["trace_sha256"] != trace_sha:
        rep.p(
            f"Warning: the faithfulness check in explain/{v}/ is of another trace file than "
            f"traces/{v}.parquet (SHA-256 {data['meta']['trace_sha256'][:12]}…, the trace "
            f"file's {trace_sha[:12]}…), so it is not shown; {again} makes it again."
        )
        return
    if data["meta"]["results_version"] != EXPLAIN_VERSION:
        rep.p(
            f"Warning: the faithfulness check in explain/{v}/ was made with other definitions "
            f"of its measures (results version {data['meta']['results_version']}, this "
            f"version's {EXPLAIN_VERSION}), so it is not shown; {again} makes it again."
        )
        return
    cfg = data["meta"]["config"]
    gated = data["meta"]["variant"] != "ungated"
    has_ig = "abs_ig_fraction" in data["groups"][0]
    rep.p(
        f"The trace replayed through {v}'s policy ({cfg.get('mode', 'step')} ablation, "
        f"{cfg.get('baseline', 'mean')} baseline"
        + (
            f", integrated gradients with {cfg.get('ig_steps')} nodes"
            + (
                f", doubled up to {counted(cfg['ig_doublings'], 'time')} for a step they "
                "leave incomplete"
                if cfg.get("ig_doublings")
                else ""
            )
            if has_ig
            else ""
        )
        # (the joint actions of the trace's heads: 27 for the urban drone's three of three
        # choices; one's own env's has its own count)
        + "): how far the "
        + f"{math.prod(int(n) for n in tr.meta.action_nvec):,}-action "
        + "distribution moves (total variation, TV) when a group is masked"
        + (
            ", and how much of the recorded action's log-probability integrated gradients put on it"
            if has_ig
            else " (no integrated gradients: made with --ig-steps 0)"
        )
        + "; ranked against the gates' shares (docs/explain.md). The replay "
        "reproduced the recorded action probabilities (largest difference "
        f"{_two_digits(data['checks'].get('replay_max_prob_error'))})."
    )
    png = folder / "explain.png"
    if png.is_file():
        name = f"fig_explain_{v}.png"
        shutil.copyfile(png, fig_dir / name)
        rep.fig(
            f"Faithfulness ({v}): per group the mean share, and its fraction of the total mean "
            "ablation effect"
            + (" and of the total mean |IG|" if has_ig else "")
            # (the figure draws an ungated policy's shares, 1/K each, whose table reads "no
            # gates": the caption did not say what those bars are)
            + (
                ""
                if gated
                else f" (its gates are all 1, so each share bar is 1/K = "
                f"{1 / len(tr.meta.groups.names):.3f}: no priority to rank the effects against)"
            )
            + ".",
            f"figures/{name}",
        )
    ig_head = (["|IG| fraction"], ["rank by |IG|"]) if has_ig else ([], [])
    head = ["group", "mean share", "TV fraction", *ig_head[0], "rank by share", "rank by TV"]
    head += [*ig_head[1], "note"]
    rows = []
    for r in data["groups"]:
        row = [r["group"], r["mean_share"] if gated else "(no gates)", r["tv_fraction"]]
        row += [r["abs_ig_fraction"]] if has_ig else []
        row += [r["rank_share"] if gated else "–", r["rank_tv"]]
        row += [r["rank_abs_ig"]] if has_ig else []
        rows.append([*row, r["note"]])
    rep.table(f"Faithfulness per group ({v}; rank 1 = largest)", head, rows)
    if not gated:  # (every comparison undefined, for the one reason: said once)
        rep.p(
            f"{v} has no gates (every gate is 1), so the effects have nothing to be ranked "
            "against: no rank agreement, no alignment over time."
        )
        _ig_note(rep, data)
        return
    across = data["comparison"]["across_groups"]
    alpha = cfg["alpha"]  # (the result's level: its p's read on the same side of it)
    label = {"ablation": "ablation (TV)", "ig": "integrated gradients (|IG|)"}
    rows = [
        [
            label.get(m, m),
            x["rho_mean"],
            x["rho_std"],
            f"{x['n_defined']} of {x['n_trajectories']}",
            x["rho_of_means"],
            _p_cell(x["p_of_means"], alpha),
            _reasons_of(x.values()),
        ]
        for m, x in across["pooled"].items()
    ]
    rep.table(
        f"Rank agreement of the shares with each measure across groups ({v}; Spearman ρ over "
        "the groups compared)",
        [
            "measure",
            "ρ per trajectory, mean",
            "ρ per trajectory, std",
            "defined",
            "ρ of the means",
            "p of the means",
            "why undefined",
        ],
        rows,
    )
    for g, why in across["left_out"].items():
        rep.p(f"Left out of the rank agreement: {g} ({why}).")
    rows = [
        [
            g,
            x["rho_median"],
            x["rho_net_time_median"],
            _p_cell(x["p_eff_median"], alpha),
            x["n_significant_eff"],
            x["n_discoveries_eff"],
            _p_cell(x["q_pooled"], alpha),
            _p_cell(x["q_pooled_net_time"], alpha),
            f"{x['n_defined_eff']} of {x['n_trajectories']}",
            _reasons_of(x.values()),
        ]
        for g, x in data["comparison"]["over_time"]["summary"].items()
    ]
    d = cfg.get("trend_degree", 1)  # (a result made before the setting took out a line)
    degree = "" if d == 1 else f" (degree {d})"  # (of the trend taken out, where not a line)
    rep.table(
        f"Share against the group's own ablation effect over time ({v}; Spearman per "
        "trajectory, p* allowing for autocorrelation)",
        [
            "group",
            "median ρ",
            f"median ρ net of time{degree}",
            "median p*",
            f"p* < {float(alpha)!r}",
            f"q* < {float(alpha)!r} (Benjamini–Hochberg, all groups and trajectories)",
            "pooled q* (signed Stouffer over trajectories, groups corrected)",
            f"pooled q* net of time{degree}",
            "defined",
            "why undefined",
        ],
        rows,
    )
    _ig_note(rep, data)


#: The names of the false-discovery-rate corrections (AnalysisConfig.fdr) as the report prints them.
_FDR_NAMES = {"bh": "Benjamini–Hochberg", "by": "Benjamini–Yekutieli"}


def _tests(m: int) -> str:
    """The size of the q* family as Table 5's header names it."""
    return "no p* defined" if m == 0 else counted(m, "test", "tests")


def _two_digits(v: Any) -> str:
    """A number to 2 significant digits (0 as 0), else as the table cell reads it."""
    return f"{v:.2g}" if isinstance(v, float) and math.isfinite(v) else _cell(v)


def _percent(v: Any) -> str:
    return f"{100.0 * v:.0f} %" if isinstance(v, float) and math.isfinite(v) else _cell(v)


def _ig_note(rep: Report, data: dict[str, Any]) -> None:
    """The integrated gradients' completeness, where they were computed."""
    ig = data["checks"].get("ig_completeness")
    if ig is not None:
        first = ig.get("fraction_within_1pct_first")
        by_nodes = ig.get("rows_by_nodes") or {}
        more = sum(m for n, m in by_nodes.items() if int(n) > min(int(k) for k in by_nodes))
        rep.p(
            "Integrated gradients complete to 1 % (|Σ_k IG_k − (f(o) − f(b))| ≤ 1 % of "
            f"max(|f(o) − f(b)|, 1)) on {_percent(ig['fraction_within_1pct'])} of the "
            "steps"
            + (
                f" ({_percent(first)} at the first node count; {counted(more, 'step')} "
                "attributed again with more nodes)"
                if isinstance(first, float) and more
                else ""
            )
            + ": read the rankings, not a single step's attribution, when that is low."
        )


def write_report(
    run_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str] | None = None,
    config: AnalysisConfig | None = None,
    progress: Progress | None = None,
) -> Path:
    """Write the report of ``run_dir`` to ``out_dir`` (default RUN_DIR/report); returns the HTML.

    An existing ``out_dir`` is replaced only if it is an earlier report (nothing in it but
    ``report.html``, ``report.md`` and ``figures/``); it may not be ``run_dir`` or hold it.
    ``config``: the analysis settings; a finished analysis of a trace file made with other
    settings is redone with these. None keeps any finished analysis of the trace file as it is
    (and analyses a missing one with the defaults). ``progress`` is told of each step
    (:data:`Progress`).
    """
    check_kind(config, (AnalysisConfig, type(None)), "the analysis config")
    run = _run_folder(run_dir)
    out = check_writable_dir(Path(out_dir) if out_dir is not None else run / "report")
    if out.resolve() == run.resolve() or out.resolve() in run.resolve().parents:
        raise GatetraceError(f"the report folder {out} may not be the run folder or hold it")
    # (--out RUN/analysis: the analyses made for the report went into the folder that the
    # report then replaced, and were lost)
    for name in RUN_INPUTS:
        where = (run / name).resolve()
        if out.resolve() == where or where in out.resolve().parents:
            raise GatetraceError(
                f"the report folder {out} may not be the run folder's {name}/ or lie in it "
                "(the report reads it); name another folder, e.g. the default RUN_DIR/report"
            )
    return _write(out, lambda fig_dir: build_report(run, fig_dir, config, progress))


def write_trace_report(
    traces: Sequence[str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    config: AnalysisConfig | None = None,
    title: str | None = None,
    progress: Progress | None = None,
) -> Path:
    """Write the report of trace files that are not in a pipeline folder (e.g. from
    ``gatetrace rollout``) to ``out_dir``; returns the HTML.

    Each file is labelled by its name without ``.parquet`` and analysed with ``config`` (None:
    the defaults) in a temporary folder that is not kept; there are no training curves. The
    report folder is replaced only if it is an earlier report, as for :func:`write_report`.
    ``progress`` is told of each step (:data:`Progress`).
    """
    check_kind(config, (AnalysisConfig, type(None)), "the analysis config")
    files = trace_labels(traces)
    out = check_writable_dir(Path(out_dir))
    if any(out.resolve() in p.resolve().parents for p in files.values()):
        raise GatetraceError(f"the report folder {out} may not hold the trace files")
    name = title or ", ".join(files)

    def build(fig_dir: Path) -> Report:
        with tempfile.TemporaryDirectory(prefix="gatetrace-analysis-") as adir:
            return _build(name, files, None, Path(adir), fig_dir, config, progress=progress)

    return _write(out, build)


def _write(out: Path, build: Callable[[Path], Report]) -> Path:
    """Build a report in a temporary folder beside ``out`` and swap it in; returns the HTML."""
    if out.exists() and not _is_report_dir(out):
        raise GatetraceError(
            f"{out} exists and is not an earlier report (report.html, report.md, figures/); "
            "name another report folder"
        )

    def fill(tmp: Path) -> None:
        fig_dir = tmp / "figures"
        fig_dir.mkdir()
        rep = build(fig_dir)
        atomic_write_text(tmp / "report.md", rep.markdown() + "\n")
        atomic_write_text(tmp / "report.html", rep.html())

    swap_in_folder(out, fill)
    return out / "report.html"
