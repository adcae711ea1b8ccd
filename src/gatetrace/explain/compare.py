"""The gates against the faithfulness measures, with the analysis module's conventions.

* Across the K groups, per trajectory: Spearman ρ (and its exact p) between each group's mean
  share p̄_k and its mean ablation effect (TV) Ē_k, and between p̄_k and its mean |IG_k|;
  pooled: the mean and spread of the trajectories' ρ, and ρ of the means over all rows.
* Over time, per trajectory and group: the Spearman alignment (ρ, p, N*, p*;
  :func:`gatetrace.analysis.alignment.spearman_all`) of the share series p_{t,k} with the
  group's ablation effect series TV_{t,k}; and q*, the p* of all those alignments (every
  trajectory and group) as one family corrected for the many tests (Benjamini–Hochberg:
  :func:`gatetrace.analysis.alignment.add_q_values`); per group, the trajectories' p*
  pooled (:func:`~gatetrace.analysis.alignment.stouffer_signed`) with its q over the groups;
  and ρ net of time (:func:`~gatetrace.analysis.alignment.spearman_net_of_time_all`), what is
  left of ρ once each series' drift over the flight is taken out, with its p*, pooled per group
  in the same way with its own q.

Anything not defined is an :class:`~gatetrace.analysis.undefined.Undefined` with its reason
(a constant series, too few groups or steps); an ungated policy, whose gates are all 1, has
effects but nothing to compare them with: every comparison is undefined, saying so.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from gatetrace.analysis.alignment import (
    add_q_values,
    spearman,
    spearman_with_net_of_time,
    stouffer_signed,
)
from gatetrace.analysis.protocol import ONE_GROUP
from gatetrace.analysis.undefined import Stat, Undefined, is_defined
from gatetrace.errors import counted

__all__ = ["MEASURES", "UNGATED", "UNGATED_RANK", "compare_with_gates", "group_table"]

#: The measures compared with the shares: ``ablation`` (TV) and ``ig`` (|IG|).
MEASURES = ("ablation", "ig")
_WORDS = {"ablation": "ablation effects (TV)", "ig": "|IG|"}
_EFFECT_WORDS = {"tv": "ablation effect (TV)", "abs_ig": "|IG|"}  # (the reasons' words)
UNGATED = Undefined(
    "the ungated variant has no gates (every gate is 1): there is nothing to compare the "
    "effects with"
)


def _none_defined(rows: list[dict[str, Any]], key: str, gated: bool) -> Undefined:
    """Why no row of ``rows`` has a defined ``key``: the first row's reason."""
    if not gated:
        return UNGATED
    first = next((r for r in rows if isinstance(r[key], Undefined)), None)
    what = {"rho": "ρ", "p_eff": "p*", "rho_net_time": "ρ net of time",
            "p_net_time": "p* net of time"}.get(key, key)  # fmt: skip
    if first is None:
        return Undefined(f"no trajectory has a defined {what}")
    return Undefined(
        f"no trajectory has a defined {what} (trajectory {first['trajectory']}: "
        f"{first[key].reason})"
    )


def _named(stats: tuple[Stat, ...], first: str, second: str) -> tuple[Stat, ...]:
    """``stats`` with an undefined one's "first series" and "second series" named."""
    out = []
    for v in stats:
        if isinstance(v, Undefined):
            why = v.reason.replace("first series", first).replace("second series", second)
            v = Undefined(why)
        out.append(v)
    return tuple(out)


#: The note of a group whose columns equal the baseline at every step of the trace; ``ZERO``:
#: of one whose columns are 0 at every step, as either baseline is there.
UNMOVED_NOTE = (
    "its columns equal the baseline at every step of the trace: its effects are 0 by "
    "construction (try the other baseline)"
)
ZERO_NOTE = (
    "its columns are 0 at every step of the trace, and so is either baseline of them: its "
    "effects are 0 by construction (the trace cannot show what the policy does with it)"
)


#: The rank by share of an ungated policy's group: its shares are all 1/K, so a rank would
#: only be the group order.
UNGATED_RANK = Undefined(
    "the ungated variant has no gates (every gate is 1, every share 1/K): a rank by share "
    "would only be the group order"
)


def group_table(
    names: tuple[str, ...], shares: np.ndarray, tv: np.ndarray, kl: np.ndarray,
    dvalue: np.ndarray, ig: np.ndarray | None, unmoved: tuple[str, ...] = (),
    zero: tuple[str, ...] = (), *, gated: bool = True,
) -> list[dict[str, Any]]:  # fmt: skip
    """One row per group: its mean share, mean TV, KL, |Δv| and |IG| over every row, the
    share of the total TV and |IG| it holds, its rank (1 = largest, ties sharing the best) by
    share, TV, |IG|, and a note (``unmoved``: the groups whose columns equal the baseline at
    every step, so that their effects are 0 by construction, whatever the network does with
    them; ``zero``: those of them whose columns are 0 at every step, which the other baseline
    leaves unmoved too).
    ``gated`` False (the ungated variant): the rank by share is :data:`UNGATED_RANK`."""
    means = {
        "share": shares.mean(axis=0),
        "tv": tv.mean(axis=0),
        "kl": kl.mean(axis=0),
        "abs_dvalue": np.abs(dvalue).mean(axis=0),
    }
    if ig is not None:
        means["abs_ig"] = np.abs(ig).mean(axis=0)
    ranks = {k: _ranks(v) for k, v in means.items() if k in ("share", "tv", "abs_ig")}
    rows = []
    for j, name in enumerate(names):
        row: dict[str, Any] = {"group": name}
        for key, v in means.items():
            row[f"mean_{key}"] = float(v[j])
        for key in ("tv", "abs_ig"):
            if key in means:
                total = float(means[key].sum())
                row[f"{key}_fraction"] = (
                    float(means[key][j]) / total
                    if total > 0
                    else Undefined(f"every group's mean {_EFFECT_WORDS[key]} is 0")
                )
        for key, r in ranks.items():
            row[f"rank_{key}"] = int(r[j]) if gated or key != "share" else UNGATED_RANK
        row["note"] = (ZERO_NOTE if name in zero else UNMOVED_NOTE) if name in unmoved else ""
        rows.append(row)
    return rows


def _ranks(v: np.ndarray) -> np.ndarray:
    """1 for the largest value; equal values share the best rank of theirs (1, 2, 2, 4): ranked
    by group order, two groups of effects 0 by construction (or every group of a trace whose
    effects are all 0) read as ranked against each other, by nothing measured. A value that is
    no number ranks last (SciPy's ranks of an array holding one are all NaN, which the cast to
    whole numbers turned into the smallest int64)."""
    from scipy.stats import rankdata

    x = -np.asarray(v, dtype=np.float64)
    x[np.isnan(x)] = np.inf
    return rankdata(x, method="min").astype(np.int64)


def _too_few_groups(names: tuple[str, ...], exclude: tuple[str, ...]) -> Undefined | None:
    """Why no rank correlation across the groups compared is defined (fewer than 3 of them),
    naming those left out; None where there are enough."""
    kept = [n for n in names if n not in exclude]
    if len(kept) >= 3:
        return None
    out = [n for n in names if n in exclude]
    why = (
        f"; left out, their columns equal to the baseline at every step: {', '.join(out)}"
        if out
        else ""
    )
    return Undefined(
        f"{counted(len(kept), 'group')} compared, and a rank correlation across groups needs "
        f"at least 3{why}"
    )


def compare_with_gates(
    shares: np.ndarray,
    effects: dict[str, np.ndarray],
    slices: dict[int, slice],
    names: tuple[str, ...],
    *,
    gated: bool,
    alpha: float = 0.05,
    exclude: tuple[str, ...] = (),
    trend_degree: int = 1,
) -> dict[str, Any]:
    """The comparison of the module docstring. ``shares`` and each of ``effects`` (by measure:
    ``ablation`` TV, ``ig`` |IG|) are ``[R, K]`` over the rows of the trajectories ``slices``;
    ``gated`` False: the policy has no gates (every comparison undefined, with the reason).
    ``exclude``: groups left out of the comparison across groups (those whose effects are 0
    by construction: ranked last whatever the network does, they would make the agreement
    look better or worse than it is); their alignment over time is still given.
    ``trend_degree``: of the polynomial in the rank of time that ρ net of time takes out (1: a
    line; :func:`~gatetrace.analysis.alignment.spearman_net_of_time_all`)."""
    keep = np.array([n not in exclude for n in names])
    # (fewer than 3 groups compared: a rank correlation across them is undefined; the reason
    # read "the groups' mean shares has 0 samples" where every group was left out, as every
    # group of a trace of one step is, that step being its own mean baseline)
    few = _too_few_groups(names, exclude) if gated else None
    per_traj: list[dict[str, Any]] = []
    for tid, s in slices.items():
        for measure, e in effects.items():
            if few is not None:
                rho = p = few
            elif gated:
                rho, p = _named(
                    spearman(shares[s][:, keep].mean(axis=0), np.abs(e[s][:, keep]).mean(axis=0)),
                    "the groups' mean shares",
                    f"the groups' mean {_WORDS[measure]}",
                )
            else:
                rho = p = UNGATED
            per_traj.append({"trajectory": tid, "measure": measure, "rho": rho, "p": p})
    pooled: dict[str, Any] = {}
    for measure, e in effects.items():
        rhos = [r["rho"] for r in per_traj if r["measure"] == measure and is_defined(r["rho"])]
        if few is not None:
            rho_all = p_all = few
        elif gated:
            rho_all, p_all = _named(
                spearman(shares[:, keep].mean(axis=0), np.abs(e[:, keep]).mean(axis=0)),
                "the groups' mean shares",
                f"the groups' mean {_WORDS[measure]}",
            )
        else:
            rho_all = p_all = UNGATED
        why = UNGATED if not gated else (few or Undefined("no trajectory has a defined ρ"))
        pooled[measure] = {
            "rho_mean": float(np.mean(rhos)) if rhos else why,
            "rho_std": float(np.std(rhos, ddof=1))
            if len(rhos) > 1
            else (why if not rhos else Undefined("one trajectory has a defined ρ; no spread")),
            "n_defined": len(rhos),
            "n_trajectories": len(slices),
            "rho_of_means": rho_all,
            "p_of_means": p_all,
        }
    over_time: list[dict[str, Any]] = []
    tv = effects["ablation"]
    for tid, s in slices.items():
        for k, name in enumerate(names):
            if gated and len(names) == 1:
                # (as the analysis has it: the one share is 1 but for rounding)
                rho = p = n_eff = p_eff = net = p_net = ONE_GROUP
            elif gated:
                words = (f"the share of {name}", f"the ablation effect (TV) of {name}")
                rho, p, n_eff, p_eff, net, p_net = _named(
                    spearman_with_net_of_time(
                        shares[s, k], tv[s, k], np.arange(s.stop - s.start), trend_degree
                    ),
                    *words,
                )
            else:
                rho = p = n_eff = p_eff = net = p_net = UNGATED
            over_time.append({
                "trajectory": tid, "group": name, "n": s.stop - s.start, "rho": rho,
                "rho_net_time": net, "p": p, "n_eff": n_eff, "p_eff": p_eff, "p_net_time": p_net,
            })  # fmt: skip
    add_q_values(over_time, "p_eff", "q_eff", "bh")
    summary = {}
    for name in names:
        rows = [r for r in over_time if r["group"] == name]
        rhos = [r["rho"] for r in rows if is_defined(r["rho"])]
        peff = [r["p_eff"] for r in rows if is_defined(r["p_eff"])]
        nets = [r["rho_net_time"] for r in rows if is_defined(r["rho_net_time"])]
        summary[name] = {
            "rho_median": float(np.median(rhos)) if rhos else _none_defined(rows, "rho", gated),
            "rho_net_time_median": float(np.median(nets))
            if nets
            else _none_defined(rows, "rho_net_time", gated),
            "p_eff_median": float(np.median(peff)) if peff else _none_defined(rows, "p_eff", gated),
            "n_significant_eff": sum(p < alpha for p in peff),
            "n_discoveries_eff": sum(
                1 for r in rows if is_defined(r["q_eff"]) and r["q_eff"] < alpha
            ),
            "n_defined_eff": len(peff),
            "n_trajectories": len(rows),
        }
        both = [r for r in rows if is_defined(r["p_eff"])]
        pool = (
            stouffer_signed([r["rho"] for r in both], [r["p_eff"] for r in both])[1]
            if both
            else _none_defined(rows, "p_eff", gated)
        )
        summary[name]["p_pooled"] = pool
        net = [r for r in rows if is_defined(r["p_net_time"])]
        summary[name]["p_pooled_net_time"] = (
            stouffer_signed([r["rho_net_time"] for r in net], [r["p_net_time"] for r in net])[1]
            if net
            else _none_defined(rows, "p_net_time", gated)
        )
    add_q_values(list(summary.values()), "p_pooled", "q_pooled", "bh")
    add_q_values(list(summary.values()), "p_pooled_net_time", "q_pooled_net_time", "bh")
    return {
        "across_groups": {
            "groups": [n for n in names if n not in exclude],
            "left_out": {
                n: "its columns equal the baseline at every step: its effects are 0 by construction"
                for n in names
                if n in exclude
            },
            "per_trajectory": per_traj,
            "pooled": pooled,
        },
        "over_time": {"rows": over_time, "summary": summary},
    }
