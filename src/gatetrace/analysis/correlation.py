"""Gate correlation structure (SPEC §8, paper §4.2, Fig. 8), computed on raw gates ``g`` ``[T, K]``.

Definitions (ρ is Spearman's rank correlation across time; K categories; pairs i < j):

- Spearman matrix:  R_ij = Pearson correlation of rank(g_·i) and rank(g_·j), ties ranked by
  their average rank (as :func:`scipy.stats.spearmanr`).
- Mean absolute correlation:  MAC = (2 / (K (K − 1))) Σ_{i<j} |R_ij|.
- Decoupling index:  DI = 1 − MAC  (1: gates move independently, 0: in lock-step).
- PC1 ratio:  λ_1 / tr(C), with C the Pearson correlation matrix of the gates (so tr C = K) and
  λ_1 its largest eigenvalue: the share of the standardized gates' variance on the first principal
  component ("common mode").
- CAIR (co-activation independence ratio) for a pair: gate i is *active* at t when
  g_ti > median_t(g_·i) (strictly above its own median). With A_i the active indicator,
  CAIR_ij = P(A_i xor A_j) / P(A_i or A_j): 0 when the two are always active together, 1 when
  they are never active together; two independent gates that are each active half the time give
  (1/2) / (3/4) = 2/3. A gate at its maximum on more than half of the steps (a saturated sigmoid)
  is above its median on no step; its CAIR would read 1 with every gate, so it is undefined
  (NaN, with a note naming the gate).
- Residualized structure: z-score each gate (z = (g − mean) / std), remove the common mode
  z_res = z − (z v_1) v_1ᵀ with v_1 the first eigenvector of C, then the Spearman matrix, MAC and
  DI of z_res. When the removed component is a true common mode (about equal loadings on all
  gates), removing it leaves correlations near −1/(K − 1) between otherwise independent gates;
  when the gates have no common mode, v_1 is a direction of noise and the residual correlations
  scatter both ways. Read the residualized matrix with that in mind. The residuals are rounded
  to 9 decimals before they are ranked, so that gates which tie stay tied.

A constant gate (the ungated variant's gates are all 1) has no rank correlation: its row and
column of the matrices are undefined, and MAC, DI, the PC1 ratio and the residualized structure
are those of the other gates, computed as if the constant ones were not there (``left_out``
names them, and a note says so; before, one constant gate made them undefined for every pair).
With fewer than 2 gates that vary they are
:class:`~gatetrace.analysis.undefined.Undefined`, naming the constant gates. With only 2
gates, or 3 steps, the residualized structure is undefined: the residuals lie on one direction,
so they correlate ±1 (MAC 1, DI 0) whatever the gates.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.stats import rankdata

from gatetrace.analysis.undefined import Stat, Undefined
from gatetrace.errors import counted

__all__ = [
    "CorrelationStructure",
    "cair_matrix",
    "correlation_structure",
    "decoupling_index",
    "mean_abs_offdiag",
    "never_active",
    "pc1_ratio",
    "residualize_common_mode",
    "spearman_matrix",
]


def spearman_matrix(x: np.ndarray) -> np.ndarray:
    """``[T, K]`` → ``[K, K]`` Spearman matrix; rows/columns of constant columns are NaN."""
    x = np.asarray(x, dtype=np.float64)
    r = rankdata(x, axis=0)
    r -= r.mean(axis=0)
    norm = np.sqrt((r * r).sum(axis=0))
    with np.errstate(invalid="ignore", divide="ignore"):
        z = r / np.where(norm > 0, norm, np.nan)
    m = z.T @ z
    np.clip(m, -1.0, 1.0, out=m)
    ok = norm > 0
    m[np.arange(len(ok))[ok], np.arange(len(ok))[ok]] = 1.0
    return m


def mean_abs_offdiag(m: np.ndarray) -> float:
    """MAC = mean of |m_ij| over i < j (NaN if any such entry is NaN)."""
    iu = np.triu_indices(m.shape[0], k=1)
    return float(np.mean(np.abs(m[iu])))


def decoupling_index(m: np.ndarray) -> float:
    """DI = 1 − MAC of the correlation matrix ``m``."""
    return 1.0 - mean_abs_offdiag(m)


def pc1_ratio(c: np.ndarray) -> float:
    """λ_max(c) / tr(c) for a symmetric correlation matrix ``c`` ``[K, K]``."""
    w = np.linalg.eigvalsh(c)
    return float(w[-1] / np.trace(c))


def cair_matrix(x: np.ndarray) -> np.ndarray:
    """``[T, K]`` → ``[K, K]`` CAIR (diagonal NaN; NaN where no step has either gate active)."""
    x = np.asarray(x, dtype=np.float64)
    active = x > np.median(x, axis=0, keepdims=True)  # [T, K]
    a = active.astype(np.float64)
    both = a.T @ a  # count of steps with both active
    n_active = a.sum(axis=0)
    either = n_active[:, None] + n_active[None, :] - both
    exactly_one = either - both
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(either > 0, exactly_one / either, np.nan)
    np.fill_diagonal(out, np.nan)
    return out


def never_active(x: np.ndarray) -> list[int]:
    """Indices of the gates of ``x`` ``[T, K]`` that are above their own median on no step (at
    their maximum on more than half of the steps: the median is the maximum), for which CAIR
    is undefined."""
    x = np.asarray(x, dtype=np.float64)
    active = x > np.median(x, axis=0, keepdims=True)
    return [int(i) for i in np.flatnonzero(~active.any(axis=0))]


def residualize_common_mode(x: np.ndarray) -> np.ndarray:
    """``[T, K]`` gates → ``[T, K]`` z-scored gates with the first principal component removed."""
    x = np.asarray(x, dtype=np.float64)
    z = (x - x.mean(axis=0)) / x.std(axis=0)
    c = (z.T @ z) / z.shape[0]
    _, v = np.linalg.eigh(c)
    v1 = v[:, -1]
    return z - np.outer(z @ v1, v1)


#: Decimals the residualized z-scores are rounded to before they are ranked.
RESIDUAL_DECIMALS = 9


@dataclass
class CorrelationStructure:
    """The correlation structure of one set of gates (see the module docstring)."""

    names: tuple[str, ...]
    n_steps: int
    spearman: np.ndarray  # [K, K], NaN where undefined
    mac: Stat
    di: Stat
    pc1_ratio: Stat
    cair: np.ndarray  # [K, K], NaN on the diagonal and where undefined
    residual_spearman: np.ndarray  # [K, K]
    residual_mac: Stat
    residual_di: Stat
    notes: list[str] = field(default_factory=list)
    left_out: tuple[str, ...] = ()
    """The constant gates that MAC, DI, the PC1 ratio and the residualized structure leave out."""

    def to_dict(self) -> dict:
        """JSON-ready form; matrices as nested lists with ``None`` for undefined entries."""

        def mat(m: np.ndarray) -> list[list[float | None]]:
            return [[None if not np.isfinite(v) else float(v) for v in row] for row in m]

        return {
            "names": list(self.names),
            "n_steps": self.n_steps,
            "spearman": mat(self.spearman),
            "mac": self.mac,
            "di": self.di,
            "pc1_ratio": self.pc1_ratio,
            "cair": mat(self.cair),
            "residual_spearman": mat(self.residual_spearman),
            "residual_mac": self.residual_mac,
            "residual_di": self.residual_di,
            "notes": list(self.notes),
            "left_out": list(self.left_out),
        }


def correlation_structure(gates: np.ndarray, names: tuple[str, ...]) -> CorrelationStructure:
    """Spearman matrix, MAC, DI, PC1, CAIR and residualized matrix of ``gates`` ``[T, K]``.

    Undefined inputs (fewer than 3 steps, fewer than 2 gates, NaN, a constant gate) give
    :class:`Undefined` statistics and NaN matrix entries, with the reason in ``notes``.
    """
    g = np.asarray(gates, dtype=np.float64)
    # (gates of more columns than names gave a K × K matrix under fewer names, a wrong
    # structure without a word; a 1-D array failed in unpacking its shape)
    if g.ndim != 2 or g.shape[1] != len(names):
        raise ValueError(f"correlation_structure expects gates [T, {len(names)}], got {g.shape}")
    t, k = g.shape
    nan_k = np.full((k, k), np.nan)
    reason: str | None = None
    if k < 2:
        reason = f"correlation structure needs at least 2 gates, got {k}"
    elif t < 3:
        reason = f"correlation structure needs at least 3 steps, got {t}"
    elif not np.all(np.isfinite(g)):
        bad = int(np.count_nonzero(~np.isfinite(g)))
        reason = f"gates hold {counted(bad, 'NaN or infinite value')}"
    if reason is not None:
        u = Undefined(reason)
        return CorrelationStructure(
            names, t, nan_k, u, u, u, nan_k.copy(), nan_k.copy(), u, u, [reason]
        )

    const = [names[i] for i in range(k) if np.ptp(g[:, i]) == 0.0]
    keep = [i for i in range(k) if names[i] not in const]
    if const and len(keep) >= 2:
        # the statistics of the gates that vary, as if the constant ones were not there; the
        # constant ones' rows and columns stay undefined (a constant series has no ranks)
        sub = correlation_structure(g[:, keep], tuple(names[i] for i in keep))
        block = np.ix_(keep, keep)
        r, cair, rres = nan_k.copy(), nan_k.copy(), nan_k.copy()
        r[block], cair[block], rres[block] = sub.spearman, sub.cair, sub.residual_spearman
        left = (
            f"{gates_text(const)} constant over all steps (no gating?): MAC, DI, the PC1 ratio "
            f"and the residualized structure are of the other {len(keep)} gates"
        )
        # (the saturated gates' CAIR note is the sub-structure's own)
        return CorrelationStructure(
            names, t, r, sub.mac, sub.di, sub.pc1_ratio, cair, rres, sub.residual_mac,
            sub.residual_di, [left, *sub.notes], tuple(const),
        )  # fmt: skip
    r = spearman_matrix(g)
    cair = cair_matrix(g)
    never = never_active(g)
    for i in never:  # (constant gates are never active too)
        cair[i, :] = np.nan
        cair[:, i] = np.nan
    # the note names the saturated gates, not the constant ones
    saturated = [names[i] for i in never if names[i] not in const]
    notes: list[str] = []
    if saturated:
        notes.append(
            f"CAIR undefined for {gates_text(saturated)}: at the maximum on more than "
            "half of the steps, so never above the median (never active)"
        )
    if const:  # fewer than 2 gates vary
        u = Undefined(f"{gates_text(const)} constant over all steps (no gating?)")
        return CorrelationStructure(
            names, t, r, u, u, u, cair, nan_k.copy(), u, u, [u.reason, *notes]
        )

    mac = mean_abs_offdiag(r)
    pc1 = pc1_ratio(np.corrcoef(g, rowvar=False))
    if k < 3 or t < 4:
        # the centred gates span at most min(K, T − 1) directions; with PC1 removed, 2 gates
        # (or 3 steps) leave one direction: the residuals are one series, signed, so |ρ| = 1
        # whatever the gates
        why = (
            f"the residualized structure needs at least 3 gates, got {k}"
            if k < 3
            else f"the residualized structure needs at least 4 steps, got {t}"
        ) + (
            ": what is left after removing PC1 is one direction, so the residuals correlate "
            "±1 whatever the gates"
        )
        notes.append(why)
        u = Undefined(why)
        return CorrelationStructure(
            names, t, r, mac, 1.0 - mac, pc1, cair, nan_k.copy(), u, u, notes
        )
    # Rounded before ranking: gates that tie (saturated at 1, or equal in float32) leave
    # residuals equal up to the eigenvector's rounding, and ranking that noise gave a
    # residualized MAC that changed with the order the gates were listed in (1.0 against 0.81);
    # z-scores are O(1), so 1e-9 is far below any real difference and far above the noise.
    zres = np.round(residualize_common_mode(g), RESIDUAL_DECIMALS)
    # A gate that is (numerically) all common mode has nothing left after removal.
    left = zres.std(axis=0)
    flat = [names[i] for i in range(k) if left[i] < 1e-9]
    if flat:
        are = "is" if len(flat) == 1 else "are"
        why = f"{gates_text(flat)} {are} entirely common mode; nothing left after removing PC1"
        notes.append(why)
        rres = spearman_matrix(np.where(left < 1e-9, 0.0, zres))
        rmac: Stat = Undefined(why)
        rdi: Stat = Undefined(why)
    else:
        rres = spearman_matrix(zres)
        rmac = mean_abs_offdiag(rres)
        rdi = 1.0 - rmac
    return CorrelationStructure(names, t, r, mac, 1.0 - mac, pc1, cair, rres, rmac, rdi, notes)


def gates_text(names: Any) -> str:
    """``gate wind`` or ``gates wind, penalty`` (the notes' wording)."""
    return f"gate{'' if len(names) == 1 else 's'} {', '.join(names)}"
