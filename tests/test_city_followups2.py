"""Follow-ups of the city review: what docs/city.md says of the built-in cities and sites."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from gatetrace.city.manhattan import ManhattanConfig, manhattan_city


def _widths(seed: int) -> np.ndarray:
    city = manhattan_city(ManhattanConfig(seed=seed))
    return np.array([b.footprint.bounds[2] - b.footprint.bounds[0] for b in city.buildings])


def test_seed_0_lot_widths_are_as_docs_city_md_gives_them() -> None:
    # docs/city.md said "lots 22–60 m wide"; a block's last lot takes the rest under 22 m
    w = _widths(0)
    assert len(w) == 306
    assert int((w > 60.0 + 1e-6).sum()) == 10
    assert round(float(w.max()), 2) == 77.44


@settings(max_examples=10)
@given(st.integers(0, 10_000))
def test_lots_are_22_to_82_m_wide_for_every_seed(seed: int) -> None:
    w = _widths(seed)
    assert w.min() >= 22.0 - 0.011  # (coordinates rounded to 1 cm)
    assert w.max() < 82.0 + 0.011
