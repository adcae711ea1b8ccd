"""The false-positive rates of Spearman's p and of the autocorrelation-adjusted p* quoted in
docs/analysis.md ("Choices that differ from or add to the paper").

Pairs of independent stationary AR(1) series x_t = φ x_(t−1) + e_t (so any correlation between
them is chance) are tested with ``gatetrace.analysis.alignment.spearman_all``; the table gives,
per φ and length N, the share of pairs with p < α and with p* < α (a test that holds its level
gives about α) and the median effective number of pairs N*. A second table pools groups of
``--pool`` such pairs of N = 200 (independent "trajectories") with the analysis' signed Stouffer
test on their (ρ, p*) and gives the share of groups whose pooled p < α, which again should be
about α. A third table adds to both series of a pair of N = 200 the same linear trend, rising by
``trend`` stationary standard deviations over the series (a share and an observation that both
drift over a flight), and gives the share of pairs with p* < α and with the p* of ρ net of time
(``spearman_net_of_time_all``) < α, and the same pooled over groups: p* takes the shared trend
for a relation, the test net of time should stay at about α. One generator, seeded once,
runs through the settings in the tables' order, so the same arguments give the same tables.

Usage: ``python scripts/spearman_autocorrelation_check.py [--pairs 400] [--seed 0] [--alpha 0.05]
[--pool 10] [--groups 200]`` (about a minute on one core).
"""

from __future__ import annotations

import argparse

import numpy as np

from gatetrace.analysis.alignment import spearman_all, spearman_net_of_time_all, stouffer_signed


def ar1(rng: np.random.Generator, n: int, phi: float) -> np.ndarray:
    """A stationary AR(1) series of ``n`` steps."""
    e = rng.standard_normal(n)
    x = np.empty(n)
    x[0] = e[0] / np.sqrt(1.0 - phi * phi)
    for t in range(1, n):
        x[t] = phi * x[t - 1] + e[t]
    return x


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=400, help="pairs of series per setting")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--alpha", type=float, default=0.05)
    ap.add_argument("--pool", type=int, default=10, help="pairs pooled per group")
    ap.add_argument("--groups", type=int, default=200, help="pooled groups per φ")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    print(f"| φ | N | p < {args.alpha:g} | p* < {args.alpha:g} | median N* |")
    print("|---|---|---|---|---|")
    for phi in (0.0, 0.5, 0.9, 0.98):
        for n in (50, 200, 1000):
            plain = adjusted = 0
            n_eff = []
            for _ in range(args.pairs):
                x, y = ar1(rng, n, phi), ar1(rng, n, phi)
                _, p, ne, pe = spearman_all(x, y)
                plain += p < args.alpha
                adjusted += isinstance(pe, float) and pe < args.alpha
                n_eff.append(ne)
            print(
                f"| {phi:g} | {n} | {plain / args.pairs:.2%} | {adjusted / args.pairs:.2%} "
                f"| {np.median(n_eff):.1f} |"
            )
    print()
    print(f"| φ | N | pairs pooled | pooled p < {args.alpha:g} (signed Stouffer on p*) |")
    print("|---|---|---|---|")
    for phi in (0.0, 0.5, 0.9, 0.98):
        hits = 0
        for _ in range(args.groups):
            rho, p_eff = [], []
            for _ in range(args.pool):
                r, _, _, pe = spearman_all(ar1(rng, 200, phi), ar1(rng, 200, phi))
                if isinstance(pe, float):
                    rho.append(r)
                    p_eff.append(pe)
            _, pooled = stouffer_signed(rho, p_eff)
            hits += isinstance(pooled, float) and pooled < args.alpha
        print(f"| {phi:g} | 200 | {args.pool} | {hits / args.groups:.2%} |")
    print()
    a = f"{args.alpha:g}"
    print(
        f"| φ | trend (σ) | p* < {a} | p* net of time < {a} | pooled p < {a} (p*) "
        f"| pooled p < {a} (net of time) |"
    )
    print("|---|---|---|---|---|---|")
    t = np.arange(200)
    for phi in (0.0, 0.5, 0.9):
        for trend in (0.0, 3.0):
            line = trend * t / t.size / np.sqrt(1.0 - phi * phi)
            single = [0, 0]
            pooled_hits = [0, 0]
            for _ in range(args.groups):
                tests: list[tuple[list[float], list[float]]] = [([], []), ([], [])]
                for _ in range(args.pool):
                    x, y = ar1(rng, 200, phi) + line, ar1(rng, 200, phi) + line
                    r, _, _, pe = spearman_all(x, y)
                    rn, pn = spearman_net_of_time_all(x, y, t)
                    for k, (rk, pk) in enumerate(((r, pe), (rn, pn))):
                        if isinstance(pk, float):
                            single[k] += pk < args.alpha
                            tests[k][0].append(rk)
                            tests[k][1].append(pk)
                for k in range(2):
                    _, pooled = stouffer_signed(*tests[k])
                    pooled_hits[k] += isinstance(pooled, float) and pooled < args.alpha
            m = args.groups * args.pool
            print(
                f"| {phi:g} | {trend:g} | {single[0] / m:.2%} | {single[1] / m:.2%} "
                f"| {pooled_hits[0] / args.groups:.2%} | {pooled_hits[1] / args.groups:.2%} |"
            )


if __name__ == "__main__":
    main()
