"""Follow-ups of a review of the analysis protocol's maths against SPEC §8 and docs/analysis.md:
each definition on small cases worked by hand or with SciPy as an independent reference."""

from __future__ import annotations

import numpy as np

from gatetrace.analysis.dtw import dtw, dtw_distance


def test_dtw_total_cost_is_symmetric_and_its_normalised_distance_follows_the_tie_rule() -> None:
    """Worked by hand (docs/analysis.md): a = 0, 1, 0, 2 against b = 1, 2, 1, 2, 0 has cheapest
    paths of cost 5 with 6 and with 5 pairs. The tie rule (diagonal, then (i−1, j), then
    (i, j−1)) takes the 6-pair one for (a, b), and for (b, a), whose 'up' is (a, b)'s 'left',
    the 5-pair one: D is symmetric, D / L is not (tests/test_analysis_dtw.py asserted it was)."""
    a, b = np.array([0.0, 1.0, 0.0, 2.0]), np.array([1.0, 2.0, 1.0, 2.0, 0.0])
    ab, ba = dtw(a, b), dtw(b, a)
    assert ab.total_cost == ba.total_cost == 5.0
    assert ab.path.tolist() == [[0, 0], [1, 1], [1, 2], [1, 3], [2, 4], [3, 4]]
    assert ba.path.tolist() == [[0, 0], [1, 1], [2, 2], [3, 3], [4, 3]]
    assert ab.distance == 5.0 / 6.0 and ba.distance == 1.0
    assert dtw_distance(a, b) == 5.0 / 6.0 and dtw_distance(b, a) == 1.0
    for x, y in ((a, b), (b, a)):  # (each a cheapest path: its local costs sum to D)
        p = dtw(x, y).path
        assert np.abs(x[p[:, 0]] - y[p[:, 1]]).sum() == 5.0
