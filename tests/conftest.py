"""Shared test settings.

Hypothesis runs derandomized (the same examples on every machine) and without per-example
deadlines, because CI machines are shared and JIT compilation makes first examples slow.
"""

from __future__ import annotations

import json

import pytest
from hypothesis import settings

settings.register_profile("gatetrace", deadline=None, derandomize=True, max_examples=50)
settings.load_profile("gatetrace")


@pytest.fixture
def geojson_site(tmp_path):
    """``write(boxes, name="site.geojson")``: a GeoJSON file in local metres of box buildings
    ``(x0, y0, x1, y1, height_m)`` under ``tmp_path``; returns its path."""

    def write(boxes, name="site.geojson"):
        features = [
            {
                "type": "Feature",
                "properties": {"height": h},
                "geometry": {
                    "type": "Polygon",
                    "coordinates": [[[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]],
                },
            }
            for x0, y0, x1, y1, h in boxes
        ]
        path = tmp_path / name
        path.write_text(json.dumps({"type": "FeatureCollection", "features": features}))
        return path

    return write
