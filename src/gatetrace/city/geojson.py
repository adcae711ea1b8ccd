"""Import building footprints from GeoJSON (e.g. an OpenStreetMap export).

Accepted input: a FeatureCollection (or a single Feature) whose Polygon and MultiPolygon
features are buildings; other geometry types (points, lines, a GeometryCollection of them)
are skipped, and an entry that is no feature of a GeoJSON geometry is refused. The ``building``
property is read as OpenStreetMap has it: a polygon tagged ``building=no`` (or ``false``,
``0``) is not a building and is always skipped; when any polygon is tagged a building
(``yes``, ``house``, …), the polygons without a ``building`` property (an export's parks and
car parks) are skipped too; when none is, every untagged polygon is a building (a plain
footprint file). OpenStreetMap's 3-D parts (``building:part``) replace their building's
outline where they cover it, each solid from the ground up to its own height (the outline
stands, at its height, where no part covers it). The city's ``notes`` say how many polygons
each rule skipped, or that the
untagged ones were taken as buildings, and how many points or lines tagged a building (no
footprint) were skipped. The tags of osmtogeojson's structured output (``properties.tags``)
and of GDAL's OSM driver (the ``other_tags`` text) are read as properties, and property names
in any case (``HEIGHT``; the lower-case name first, :func:`_case_folded`). A building's height
comes from the first of the properties ``height``, ``building:height``, ``height_m``,
``est_height``, ``heightroof``, ``height_roof``, ``bldg_height``, ``roof_height`` that the
feature has (strings like ``"12"``, ``"12 m"``, ``"40 ft"``, ``"40'"``, ``"12'6\""`` work;
a bare number is in ``height_unit``, except in the properties whose unit is fixed,
:data:`_KEY_UNITS`: New York City's ``heightroof`` in feet, ``height_m`` in metres, noted;
one of them that is no such number fails the import, naming the feature; a blank one, or a
text that says it is not known (``"NULL"``, ``"N/A"``, ``"unknown"``, ``"-"``, …), is
missing, as null is, and one of 0 or less, Microsoft's -1, is unknown: noted, and read as
missing), else from
``building:levels`` (or ``levels``, or Overture Maps' ``num_floors``) × ``levels_height_m``,
else ``default_height_m``. Overture Maps' features (:func:`_overture_kind`) are buildings
by their ``type``, its ``building_part`` features 3-D parts as OpenStreetMap's, and their
``height`` is in metres (its ``roof_height``, the roof's own height, is not read); a
feature marked underground (Overture's ``is_underground``, OpenStreetMap's
``location=underground``) is skipped. A feature that starts above the ground (``min_height``,
``building:min_level``, ``min_floor``) stands solid from the ground all the same (the height
map has no overhangs): a note counts those that close ground where nothing else stands, and
the area. Where buildings have no height, levels nor default, the import fails with their
number.

Coordinates: lon/lat (EPSG:4326, detected when every coordinate lies in [−180, 180] × [−90, 90]
and no CRS is named) are projected to a local transverse Mercator centred on the data; a CRS
named by ``crs`` or by the file's legacy ``crs`` member is transformed the same way (so feet
become metres); otherwise coordinates are taken as metres (noted where they lie beyond
:data:`PROJECTED_BEYOND` of the origin, as a projection's do).

Fit to the flight square: ``clip`` takes the square of side ``size_m`` centred on the buildings'
bounding box and clips footprints to it (the city's ``notes`` count the footprints dropped and
those cut at the square's edge); ``scale`` scales the bounding box uniformly to fit the square.
Heights are never scaled.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.errors import GEOSException
from shapely.geometry import MultiPolygon, Polygon, shape
from shapely.validation import explain_validity

from gatetrace.city.manhattan import default_towers
from gatetrace.city.model import (
    CEILING_M,
    COVERAGE_RADIUS_M,
    GEOJSON_FITS,
    HEIGHT_UNITS,
    MAX_BUILDING_HEIGHT_M,
    SQUARE_M,
    Building,
    City,
    _coordinate_problem,
)
from gatetrace.errors import GatetraceError, counted, either

__all__ = ["city_from_geojson", "load_geojson"]

FT = 0.3048  # metres per foot
_HEIGHT_KEYS = (
    "height", "building:height", "height_m", "est_height", "heightroof", "height_roof",
    "bldg_height", "roof_height",
)  # fmt: skip
#: Height properties whose unit their dataset (or their name) fixes: read in it whatever
#: ``height_unit`` says (a note counts the buildings where the two differ). New York City's
#: building footprints give ``heightroof`` (``height_roof`` in its newer releases) in feet, as
#: its data dictionary documents; ``height_m`` names its metres. ``bldg_height`` and
#: ``roof_height`` are of many municipal datasets, in either unit: ``height_unit`` applies.
_KEY_UNITS = {"heightroof": "ft", "height_roof": "ft", "height_m": "m", "overture": "m"}
_KEY_SOURCES = {
    "overture": "as Overture Maps' schema gives it",
    "heightroof": "as New York City's building footprints document it",
    "height_roof": "as New York City's building footprints document it",
    "height_m": "as its name says",
}
#: The height properties of an Overture Maps feature (read in metres), and of one that
#: describes its roof (:func:`_roof_described`): their ``roof_height`` is the height of the
#: roof alone, from the eaves up, not the building's.
_OVERTURE_HEIGHT_KEYS = tuple(k for k in _HEIGHT_KEYS if k != "roof_height")
_LEVEL_KEYS = ("building:levels", "levels", "num_floors")  # (num_floors: Overture Maps')
_NUM = re.compile(r"^\s*([-+]?\d+(?:[.,]\d+)?)\s*(m|meters?|metres?|ft|feet|foot|'|)\s*$", re.I)
# feet and inches as OpenStreetMap writes them: 12'6" (12.5 ft), 7' 4"
_FEET_INCHES = re.compile(r"""^\s*\+?(\d+)\s*'\s*(\d+(?:\.\d+)?)\s*"\s*$""")
# "1,250": a decimal comma (1.25) or a thousands separator (1250)? Neither is assumed.
_AMBIGUOUS_COMMA = re.compile(r"^\s*[-+]?\d{1,3},\d{3}(?!\d)")


def _parse_height(value: Any, unit: str) -> float | None:
    if isinstance(value, bool) or value is None:
        return None
    if isinstance(value, int | float):
        try:
            v = float(value)
        except OverflowError:  # a 400-digit integer
            return None
        return v * (FT if unit == "ft" else 1.0) if math.isfinite(v) else None
    fi = _FEET_INCHES.match(str(value))  # (it was "not a number": the import failed)
    if fi:
        return (float(fi.group(1)) + float(fi.group(2)) / 12.0) * FT
    m = _NUM.match(str(value))
    if not m:
        return None
    v = float(m.group(1).replace(",", "."))
    suffix = m.group(2).lower()
    if suffix in ("ft", "feet", "foot", "'"):
        return v * FT
    if suffix == "":
        return v * (FT if unit == "ft" else 1.0)
    return v


def _feature_height(
    props: Mapping[str, Any],
    unit: str,
    levels_height_m: float,
    default: float | None,
    keys: tuple[str, ...] = _HEIGHT_KEYS,
) -> tuple[float | None, bool, str | None]:
    """The feature's height (None: none), whether a height property of 0 or less was read
    as unknown (Microsoft's building footprints write -1 for an unknown height, a shapefile's
    empty number field reads 0; the next height property, the levels or ``default`` apply),
    and the height property the height came from (None: levels or ``default``). A property of
    :data:`_KEY_UNITS` is read in its own unit, the others in ``unit``; ``keys``: the height
    properties read, in order."""
    for k in keys:  # (level counts such as OSM's "2;3" are only skipped)
        v = props.get(k)
        if isinstance(v, str) and _AMBIGUOUS_COMMA.match(v):
            raise ValueError(
                f"its {_spelt(props, k)!r} of {v!r} is ambiguous (a decimal comma or a thousands "
                "separator); write the number with a decimal point and no separator"
            )
        if not _missing(v) and _parse_height(v, unit) is None:  # (blank is null: missing)
            # present but not a height: an error, not the default height in disguise
            # (an integer float() overflows on: it printed the whole number, and called it
            # not a number)
            k = _spelt(props, k)
            if isinstance(v, int) and not isinstance(v, bool):
                digits = len(str(abs(v)))
                raise ValueError(f"its {k!r} of {digits} digits is too large for a height")
            shown = repr(v) if len(repr(v)) <= 60 else f"{repr(v)[:57]}..."
            raise ValueError(f"its {k!r} of {shown} is not a number (with m or ft)")
    unknown = False
    for k in keys:
        h = _parse_height(props.get(k), _KEY_UNITS.get(k, unit))
        if h is not None and h <= 0.0:  # (no building is 0 m tall: "unknown")
            unknown = True
        elif h is not None:
            return h, unknown, k
    for k in _LEVEL_KEYS:
        lv = _parse_height(props.get(k), "m")
        if lv is not None and lv > 0:
            return lv * levels_height_m, unknown, None
    return default, unknown, None


def _named_crs(data: Mapping[str, Any]) -> str | None:
    """The CRS that the file's legacy ``crs`` member names (None: none).

    A member that names no CRS gatetrace can read (a ``link``, a name that is not a string) is
    an error: ignoring it took the coordinates as metres or lon/lat whatever it said."""
    crs = data.get("crs")
    if crs is None or (isinstance(crs, Mapping) and not crs):
        return None
    if isinstance(crs, str) and crs.strip():  # not GeoJSON's form, but unambiguous
        name: Any = crs
    elif isinstance(crs, Mapping):
        props = crs.get("properties") or {}
        if not isinstance(props, Mapping):
            raise GatetraceError(
                "the GeoJSON's legacy 'crs' member has 'properties' that is not an object "
                f"(got {type(props).__name__})"
            )
        name = props.get("name")
        code = props.get("code")  # the pre-2008 form {"type": "EPSG", "properties": {"code": n}}
        if name is None and isinstance(code, int) and not isinstance(code, bool):
            name = f"EPSG:{code}"
    else:
        name = None
    if not (isinstance(name, str) and name.strip()):
        shown = json.dumps(crs, default=str)
        raise GatetraceError(
            f"the GeoJSON's legacy 'crs' member {shown[:120]}{'…' if len(shown) > 120 else ''} "
            "names no CRS that can be read (it needs properties.name, e.g. 'EPSG:2263'); give "
            "the CRS with --crs (geojson_crs), or 'local' for metres as they are"
        )
    return name


def city_from_geojson(
    data: Mapping[str, Any],
    *,
    height_unit: str = "m",
    fit: str = "clip",
    default_height_m: float | None = None,
    levels_height_m: float = 3.0,
    crs: str | None = None,
    repair: bool = False,
    size_m: float = SQUARE_M,
    ceiling_m: float = CEILING_M,
    name: str = "geojson",
) -> City:
    """A :class:`City` from a parsed GeoJSON object (see the module docstring for the rules)."""
    if height_unit not in HEIGHT_UNITS:
        raise GatetraceError(
            f"GeoJSON height unit must be {either(HEIGHT_UNITS)}, got {height_unit!r}"
        )
    if fit not in GEOJSON_FITS:
        raise GatetraceError(f"GeoJSON fit must be {either(GEOJSON_FITS)}, got {fit!r}")
    # (a bad one was blamed on the first feature that took it: "feature 0 has a non-positive
    # height", and a string was a TypeError)
    for what, value in (("default height", default_height_m), ("levels height", levels_height_m)):
        if (value is not None or what == "levels height") and not (
            isinstance(value, int | float)
            and not isinstance(value, bool)
            and 0.0 < value <= MAX_BUILDING_HEIGHT_M
        ):
            none = "None or " if what == "default height" else ""
            raise GatetraceError(
                f"GeoJSON {what} must be {none}a number of metres in "
                f"(0, {MAX_BUILDING_HEIGHT_M:g}], got {value!r}"
            )
    if not isinstance(data, Mapping) or data.get("type") not in ("FeatureCollection", "Feature"):
        if isinstance(data, Mapping) and {"buildings", "size_m"} <= data.keys():
            raise GatetraceError(  # (a city description, which only the wind commands take)
                "GeoJSON input must be a FeatureCollection or a Feature, got a city description "
                "(City.to_dict: 'buildings', 'size_m'), which the wind commands take with "
                "--city-file"
            )
        # (it did not say what it got: a bare building polygon, a TopoJSON file, a list)
        kind = data.get("type") if isinstance(data, Mapping) else None
        if kind in _GEOMETRY_TYPES:
            got = (
                f"a bare {kind} geometry, which has no properties for a building's height: wrap "
                'it in a Feature, {"type": "Feature", "geometry": …, "properties": {"height": …}}'
            )
        elif isinstance(data, Mapping) and kind is None and "spatialReference" in data:
            got = (
                "an Esri JSON feature set (ArcGIS's f=json: 'spatialReference', 'rings'): ask the "
                "service for f=geojson, or convert it (ogr2ogr -f GeoJSON)"
            )
        elif kind == "Topology":
            got = "a TopoJSON Topology: convert it to GeoJSON first (e.g. topojson's topo2geo)"
        elif isinstance(data, Mapping):
            got = "an object without a 'type'" if kind is None else f"type {str(kind)[:40]!r}"
        else:
            got = f"a JSON {_json_kind(data)}"
        raise GatetraceError(f"GeoJSON input must be a FeatureCollection or a Feature, got {got}")
    feats = data.get("features", []) if data["type"] == "FeatureCollection" else [data]
    if not isinstance(feats, list):
        raise GatetraceError("GeoJSON 'features' must be a list")
    for k, f in enumerate(feats):
        _check_feature(k, f)
    missing = 0
    repaired: list[int] = []
    n_buildings = 0
    # A file that tags its buildings (OpenStreetMap: "building": "yes", "house", …) also holds
    # other areas (parks, car parks, …): then only the tagged polygons are buildings. A polygon
    # tagged "building": "no" is none in any file (it made a file of such polygons and untagged
    # footprints count as one that tags its buildings, and so skipped every footprint).
    # (each feature's tags read once: a GDAL export's other_tags text is parsed to read them)
    # Overture Maps' features (known by their theme or sources) tag no building: their type
    # says what each is, a building or a building_part (read as OpenStreetMap's 3-D parts)
    kinds = [_overture_kind(f) for f in feats]
    overture = [kind is not None for kind in kinds]
    read = [_tags(f) for f in feats]  # (each feature's, read once: see _osm_tags)
    building_tags = [
        True if kind == "building" else _building_tag(t)
        for t, kind in zip(read, kinds, strict=True)
    ]
    part_tags = [
        kind == "building_part" or _part_tag(t) for t, kind in zip(read, kinds, strict=True)
    ]
    # a building mapped as a point (an OpenStreetMap node) or a line has no footprint
    no_footprint = sum(
        t is True and not _is_polygon(f) for f, t in zip(feats, building_tags, strict=True)
    )
    tags = [t if _is_polygon(f) else None for f, t in zip(feats, building_tags, strict=True)]
    # OpenStreetMap's 3-D parts ("building:part": "yes", …): where they cover their building's
    # outline they replace it, each at its own height
    is_part = [_is_polygon(f) and p for f, p in zip(feats, part_tags, strict=True)]
    tagged = any(tags) or any(is_part)
    for k, f in enumerate(feats):  # (one that a polygon of its tags would be a building)
        building = building_tags[k]
        if _polygon_collection(f) and (
            building or part_tags[k] or (building is None and not tagged)
        ):
            raise GatetraceError(
                f"GeoJSON feature {k} is a GeometryCollection with polygons (or members that "
                "are not points or lines), whose footprints the import does not read: give "
                "each building a Polygon or MultiPolygon feature of its own"
            )
    untagged = not_buildings = sentinels = underground = 0
    own_unit: dict[str, int] = {}  # (buildings whose height key's own unit is not height_unit)
    grounds: list[float] = []  # (ground elevations given, in feet: NYC's groundelev)
    raised: set[int] = set()  # (the features that start above the ground: min_height > 0)
    with_parts: list[int] = []  # (Overture buildings that say they have parts: has_parts)
    outlines: list[tuple[Polygon, float | None]] = []
    outline_of: list[int] = []  # (the feature of each outline piece)
    part_polys: list[tuple[Polygon, float]] = []
    part_of: list[int] = []  # (the feature of each part piece)
    for k, f in enumerate(feats):
        if not _is_polygon(f):
            continue
        if tags[k] is False and not is_part[k]:
            not_buildings += 1
            continue
        if tagged and tags[k] is None and not is_part[k]:
            untagged += 1
            continue
        if _underground(read[k]):  # (no obstacle to a flight)
            underground += 1
            continue
        n_buildings += 1
        if kinds[k] == "building" and _tag(read[k], "has_parts") in ("true", "yes", "1"):
            with_parts.append(k)
        geom = f["geometry"]
        bad = _coordinate_problem(geom.get("coordinates"))
        if bad is not None:
            raise GatetraceError(f"GeoJSON feature {k} has {bad}")
        plan = _plan_coordinates(geom["type"], geom["coordinates"])
        if isinstance(plan, str):
            raise GatetraceError(f"GeoJSON feature {k}'s {geom['type']} coordinates {plan}")
        try:
            g = shape({"type": geom["type"], "coordinates": plan})
            xy = shapely.get_coordinates(g)
            finite = bool(np.isfinite(xy).all())
        except (
            ValueError, TypeError, AttributeError, IndexError, KeyError, OverflowError,
            GEOSException,
        ) as exc:  # fmt: skip
            raise GatetraceError(
                f"GeoJSON feature {k} has malformed coordinates ({exc!r})"
            ) from None
        if not finite:
            raise GatetraceError(f"GeoJSON feature {k} has non-finite coordinates (NaN or ±inf)")
        if xy.size and np.abs(xy).max() > MAX_COORDINATE:  # (GEOS failed on its overflow)
            raise GatetraceError(
                f"GeoJSON feature {k} has a coordinate of {np.abs(xy).max():g}, beyond "
                f"±{MAX_COORDINATE:g}, which no map's coordinates reach (a damaged file?)"
            )
        if g.is_empty:
            raise GatetraceError(f"GeoJSON feature {k} is an empty or zero-area polygon")
        if not g.is_valid:
            why = explain_validity(g)
            # make_valid may nest a MultiPolygon in a GeometryCollection (with the lines of a
            # collapsed spike): take the parts of the parts
            fixed = [
                p for p in shapely.get_parts(shapely.get_parts(shapely.make_valid(g)))
                if isinstance(p, Polygon) and p.area > 0.0
            ]  # fmt: skip
            if not fixed:  # collinear or repeated points
                raise GatetraceError(
                    f"GeoJSON feature {k} is an empty or zero-area polygon ({why})"
                )
            if not repair:
                raise GatetraceError(
                    f"GeoJSON feature {k} is not a valid polygon ({why}); self-intersecting "
                    "footprints are repaired only when asked (--repair, or --env-set "
                    "geojson_repair=true where a command takes env settings)"
                )
            g = MultiPolygon(fixed)  # shapely's make_valid: the same area, split where it crosses
            repaired.append(k)
        if g.area <= 0.0:
            raise GatetraceError(f"GeoJSON feature {k} is an empty or zero-area polygon")
        props = f.get("properties")
        if props is None:
            props = {}
        elif not isinstance(props, Mapping):
            raise GatetraceError(
                f"GeoJSON feature {k} has 'properties' that is not an object "
                f"(got {type(props).__name__})"
            )
        props = read[k] if read[k] is not None else {}
        # (Overture's in metres by its schema; its roof_height, as beside a roof's shape, is
        # the roof's own: roof:height)
        unit = "m" if overture[k] else height_unit
        keys = _OVERTURE_HEIGHT_KEYS if overture[k] or _roof_described(props) else _HEIGHT_KEYS
        try:
            h, sentinel, key = _feature_height(props, unit, levels_height_m, default_height_m, keys)
        except ValueError as exc:
            raise GatetraceError(f"GeoJSON feature {k}: {exc}") from None
        sentinels += sentinel
        fixed = "overture" if overture[k] else key
        if (
            key is not None
            and _bare(props.get(key))
            and _KEY_UNITS.get(fixed, height_unit) != height_unit
        ):
            own_unit[fixed] = own_unit.get(fixed, 0) + 1
        grounds.extend(_ground_elevation(props))
        if _raised(props, unit):
            raised.add(k)
        pieces = [q for q in shapely.get_parts(g) if isinstance(q, Polygon) and q.area > 0.0]
        if h is None:
            if is_part[k]:
                missing += 1
            else:  # (a height is needed only where no part covers it: counted below)
                outlines.extend((q, None) for q in pieces)
                outline_of.extend(k for _ in pieces)
            continue
        if h > MAX_BUILDING_HEIGHT_M:  # (inf too: 1e308 levels × 3 m read "non-positive")
            raise GatetraceError(
                f"GeoJSON feature {k} has a height of {h:g} m, above {MAX_BUILDING_HEIGHT_M:g} m "
                f"and taller than any building (height unit {height_unit!r}: a wrong unit?)"
            )
        if not (h > 0.0 and math.isfinite(h)):
            raise GatetraceError(f"GeoJSON feature {k} has a non-positive height ({h} m)")
        (part_polys if is_part[k] else outlines).extend((q, float(h)) for q in pieces)
        (part_of if is_part[k] else outline_of).extend(k for _ in pieces)
    if n_buildings == 0:
        why = (
            f" (its {counted(not_buildings, 'polygon')} {'is' if not_buildings == 1 else 'are'} "
            "tagged building=no: not a building)"
            if not_buildings
            else ""
        )
        if underground:
            why += (
                f" ({counted(underground, 'building')} {'is' if underground == 1 else 'are'} "
                "underground, is_underground=true or location=underground: skipped)"
            )
        raise GatetraceError(f"the GeoJSON holds no Polygon or MultiPolygon building features{why}")

    def check_heights(outlines_missing: int) -> None:
        # (``missing``: the parts without a height; they do not take their outline's, which
        # OpenStreetMap gives as the whole building's, its tallest part's)
        n = missing + outlines_missing
        if n:
            parts = (
                f" ({missing} of them {'a building:part' if missing == 1 else 'building:parts'}: "
                "a part does not take its outline's height)"
                if missing
                else ""
            )
            zero = (
                f" ({sentinels} {'has' if sentinels == 1 else 'have'} a height of 0 or less, "
                "read as unknown)"
                if sentinels
                else ""
            )
            raise GatetraceError(
                f"{n} of {n_buildings} GeoJSON buildings have no height (properties "
                f"{', '.join(_HEIGHT_KEYS + _LEVEL_KEYS)}){parts}{zero}; give a default height "
                "(--default-height, or --env-set geojson_default_height_m=H where a command "
                "takes env settings)"
            )

    def unknown(outlines: list[tuple[Polygon, float | None]], of: list[int]) -> int:
        return len({k for (_, h), k in zip(outlines, of, strict=True) if h is None})

    if not part_polys:  # (before the coordinates are looked at, as without parts)
        check_heights(unknown(outlines, outline_of))
    named = crs or _named_crs(data)
    overridden = _crs_overridden(crs, data)
    unnamed = _unnamed_metres([q for q, _ in [*outlines, *part_polys]], named)

    def name_of(k: int) -> str:  # (how an error names feature k: only a stray's is built)
        return _label(k, feats[k])

    projected = _project([*outlines, *part_polys], named, [*outline_of, *part_of], name_of)
    outlines, part_polys = projected[: len(outlines)], projected[len(outlines) :]
    covered = 0
    if part_polys:  # an outline needs a height only where no part covers it
        outlines, outline_of, covered = _outside_parts(
            outlines, outline_of, [q for q, _ in part_polys]
        )
        check_heights(unknown(outlines, outline_of))
    every = [*outlines, *part_polys]
    of = [k for (_, h), k in zip(every, [*outline_of, *part_of], strict=True) if h is not None]
    polys = [(q, h) for q, h in every if h is not None]
    kept_of: list[int] = []
    city = _fit(polys, fit, size_m, ceiling_m, name, of, kept_of, name_of)
    # the notes below go after the fit's (the repair's before them), all in one rebuild of
    # the city at the end (each note rebuilt and re-checked the whole city)
    lead: list[str] = []
    notes: list[str] = []
    features = len(set(kept_of))
    if features != len(city.buildings):  # (the count that city show and info give is of these)
        note = (
            f"the city's {counted(len(city.buildings), 'building')} are the footprint pieces "
            f"of {counted(features, 'GeoJSON feature')} (each polygon of a MultiPolygon, and "
            "each piece that the square's edge or 3-D parts split a footprint into, counts as "
            "one)"
        )
        notes.append(note)
    if part_polys:
        n = sum(is_part)
        n_overture = sum(
            p and kind == "building_part" for p, kind in zip(is_part, kinds, strict=True)
        )
        note = (
            f"{counted(n, 'GeoJSON building:part feature')} (3-D "
            f"{'part' if n == 1 else 'parts'}) replaced the building outlines where "
            f"{'it covers' if n == 1 else 'they cover'} them, each part solid from the ground "
            "up to its height"
            + (f" ({counted(covered, 'outline')} covered whole)" if covered else "")
            + (
                f"; {n_overture} of them {'is' if n_overture == 1 else 'are'} Overture Maps' "
                "building_part features, read as 3-D parts"
                if n_overture
                else ""
            )
        )
        notes.append(note)
    closing = _closed_under(city, kept_of, raised)
    if closing:  # (a skyway stood from the ground without a word, closing the street under it)
        shown = ", ".join(map(str, sorted(closing)[:10])) + (", …" if len(closing) > 10 else "")
        n = len(closing)
        note = (
            f"{counted(n, 'GeoJSON building')} or {'part' if n == 1 else 'parts'} "
            f"({'feature' if n == 1 else 'features'} {shown}) "
            f"{'starts' if n == 1 else 'start'} above the ground (min_height, building:min_level"
            " or min_floor above 0, or NYC's feat_code of a sky bridge or cantilevered building: "
            "a skyway, a bridge between buildings, an overhang), but the height map has no "
            "overhangs: "
            f"{'it stands' if n == 1 else 'each stands'} solid from the ground up to its height, "
            f"closing {sum(closing.values()):,.0f} m² of ground under "
            f"{'it' if n == 1 else 'them'} where nothing else stands (a street under a skyway is "
            "closed to flight; leave such features out of the file where the way under them "
            "matters)"
        )
        notes.append(note)
    if sentinels:  # (-1, Microsoft's "unknown", failed the import on its first feature)
        note = (
            f"{counted(sentinels, 'GeoJSON building')} {'has' if sentinels == 1 else 'have'} a "
            "height of 0 or less (Microsoft's building footprints write -1 for unknown, a "
            "shapefile's empty number field reads 0), read as unknown as a missing height is: "
            f"{'its' if sentinels == 1 else 'their'} next height property, else levels (× "
            f"{levels_height_m:g} m), else the default height stand instead"
        )
        notes.append(note)
    for key, n in own_unit.items():  # (heightroof, NYC's feet, was not read: no height)
        unit_name = {"ft": "feet", "m": "metres"}[_KEY_UNITS[key]]
        spelt = "Overture Maps' 'height'" if key == "overture" else repr(key)
        note = (
            f"{counted(n, 'GeoJSON building')} took {'its' if n == 1 else 'their'} height from "
            f"{spelt}, read in {unit_name} {_KEY_SOURCES[key]}, not in the height unit "
            f"{height_unit!r} (--height-unit applies to the other height properties)"
        )
        notes.append(note)
    if grounds:
        note = (
            f"{counted(len(grounds), 'GeoJSON building')} "
            f"{'gives' if len(grounds) == 1 else 'give'} a ground elevation ('groundelev' or "
            "'ground_elevation', New York City's, in feet above sea level: "
            f"{min(grounds):,.4g} to {max(grounds):,.4g} ft), which is not read: the city's "
            "ground is flat at z = 0, and each height stands from it"
        )
        notes.append(note)
    if unnamed is not None:
        notes.append(unnamed)
    if overridden is not None:
        notes.append(overridden)
    twice = _repeated(city)
    if twice:  # (counted among the buildings without a word: two extracts joined, say)
        note = (
            f"{counted(twice, 'GeoJSON building footprint')} "
            f"{'repeats' if twice == 1 else 'repeat'} another's outline exactly (a feature given "
            "twice, as where two overlapping extracts are joined): counted among the buildings, "
            "the taller of them stands"
        )
        notes.append(note)
    if repaired:
        shown = ", ".join(map(str, repaired[:10])) + (", …" if len(repaired) > 10 else "")
        note = (
            f"{counted(len(repaired), 'invalid GeoJSON footprint')} "
            f"{'was' if len(repaired) == 1 else 'were'} repaired with shapely's "
            f"make_valid (features {shown})"
        )
        lead.append(note)
    if with_parts:  # (downloaded without its parts: the tallest part's height stood over all)
        of_parts = {_tag(t, "building_id") for t, kind in zip(read, kinds, strict=True)
                    if kind == "building_part"}  # fmt: skip
        lacking = [k for k in with_parts if _overture_id(feats[k], read[k]) not in of_parts]
        if lacking:
            n = len(lacking)
            note = (
                f"{counted(n, 'Overture Maps building')} {'has' if n == 1 else 'have'} 3-D "
                "parts (has_parts) that the file does not hold: "
                f"{'it stands' if n == 1 else 'each stands'} "
                "at its own height (its tallest part's, as Overture gives it) over its whole "
                "footprint; download its parts too (overturemaps download --type=building_part) "
                "and give them in the same file, to be read as 3-D parts"
            )
            notes.append(note)
    if underground:
        note = (
            f"{counted(underground, 'GeoJSON building')} underground (Overture Maps' "
            "is_underground=true, OpenStreetMap's location=underground) "
            f"{'was' if underground == 1 else 'were'} skipped: no obstacle above the ground"
        )
        notes.append(note)
    tag_notes = _tag_notes(n_buildings, untagged, not_buildings, tagged, no_footprint)
    return dataclasses.replace(city, notes=(*lead, *city.notes, *notes, *tag_notes))


#: Properties that describe a building's roof (OpenStreetMap's ``roof:*`` tags, as written with
#: ``:`` or, by tools that write shapefiles, ``_``; Overture's): beside them, ``roof_height`` is
#: the roof's own height (``roof:height``, from the eaves up), not the building's.
_ROOF_KEYS = tuple(
    f"roof{sep}{what}"
    for what in ("shape", "levels", "direction", "orientation", "material", "colour", "color")
    for sep in (":", "_")
)


def _roof_described(props: Mapping[str, Any]) -> bool:
    """Whether the feature describes its roof (:data:`_ROOF_KEYS`), so that a ``roof_height``
    of it is the roof's own height."""
    return any(not _missing(props.get(k)) for k in _ROOF_KEYS)


def _raised(props: Mapping[str, Any], unit: str) -> bool:
    """Whether the feature starts above the ground: a ``min_height`` (in ``unit`` where it is
    a bare number), an OpenStreetMap ``building:min_level`` or an Overture ``min_floor``
    above 0 (one that is no number is not read), or New York City's feature code
    (``feat_code``) of a sky bridge or a cantilevered building."""
    low = _parse_height(props.get("min_height"), unit)
    levels = [_parse_height(props.get(k), "m") for k in ("building:min_level", "min_floor")]
    if any(v is not None and v > 0.0 for v in (low, *levels)):
        return True
    # New York City's sky bridges (feature code 2110) and cantilevered buildings (1006)
    nyc = any(not _missing(props.get(k)) for k in ("heightroof", "height_roof"))
    code = next((props[k] for k in ("feat_code", "feature_code") if k in props), None)
    return nyc and str(code).strip().removesuffix(".0") in _NYC_RAISED_CODES


#: New York City's building footprint feature codes of pieces raised above the street.
_NYC_RAISED_CODES = frozenset({"2110", "1006"})  # (sky bridge, cantilevered building)


def _closed_under(city: City, kept_of: list[int], raised: set[int]) -> dict[int, float]:
    """The ground area (m²) that each feature of ``raised`` closes: its footprint where no
    building that stands from the ground does (a part on a podium closes none); the features
    that close 1 m² or more only. ``kept_of``: the feature of each of the city's buildings."""
    if not raised:
        return {}
    grounded = [
        b.footprint for b, k in zip(city.buildings, kept_of, strict=True) if k not in raised
    ]
    tree = shapely.STRtree(grounded)  # (each cut by the ones it meets: a city has thousands)
    pieces: dict[int, list[Polygon]] = {}
    for b, k in zip(city.buildings, kept_of, strict=True):
        if k in raised:
            pieces.setdefault(k, []).append(b.footprint)
    closed = {}
    for k, ps in pieces.items():
        own = shapely.union_all(ps)
        near = tree.query(own, predicate="intersects")
        under = shapely.union_all([grounded[i] for i in near]) if near.size else None
        closed[k] = (own if under is None else own.difference(under)).area
    return {k: a for k, a in closed.items() if a >= 1.0}


def _overture_kind(feature: Any) -> str | None:
    """``"building"`` or ``"building_part"`` for a feature of Overture Maps' buildings theme
    (its ``theme`` is ``buildings``, or its ``sources`` list the datasets it came from, as
    Overture's every feature does), by its ``type`` (or the parent ``building_id`` that only
    a part has); None for a feature of another source."""
    props = feature.get("properties") if isinstance(feature, Mapping) else None
    if not isinstance(props, Mapping):
        return None
    props = _case_folded(props)  # (no OpenStreetMap tags text to parse: Overture has none)
    sources = props.get("sources")
    if isinstance(sources, str) and sources.lstrip().startswith("["):  # (GDAL writes it as text)
        try:
            sources = json.loads(sources)
        except (ValueError, RecursionError):
            sources = None
    listed = (
        isinstance(sources, list)
        and bool(sources)
        and all(isinstance(x, Mapping) and "dataset" in x for x in sources)
    )
    theme = props.get("theme")
    if not (listed or (isinstance(theme, str) and theme.strip().lower() == "buildings")):
        return None
    kind = props.get("type")
    if (isinstance(kind, str) and kind.strip().lower() == "building_part") or (
        not _missing(props.get("building_id"))
    ):
        return "building_part"
    return "building"


def _overture_id(feature: Any, tags: Mapping[str, Any] | None) -> str | None:
    """An Overture feature's ``id`` (a property, of its ``tags``: :func:`_tags`; the
    feature's own where that is absent), as lower-case text, as :func:`_tag` gives a part's
    ``building_id``."""
    own = _tag(tags, "id")
    if own is None and isinstance(feature, Mapping) and feature.get("id") is not None:
        own = str(feature["id"]).strip().lower() or None
    return own


def _bare(value: Any) -> bool:
    """Whether a height property's value is a bare number (no ``m`` or ``ft`` of its own), so
    that the unit it is read in matters."""
    if isinstance(value, int | float) and not isinstance(value, bool):
        return True
    m = _NUM.match(str(value))
    return m is not None and m.group(2) == ""


def _ground_elevation(props: Mapping[str, Any]) -> list[float]:
    """The feature's ground elevation above sea level in feet, as New York City's building
    footprints give it (``groundelev``, ``ground_elevation``): ``[value]``, or ``[]`` where it
    has none that is a number."""
    for k in ("groundelev", "ground_elevation"):
        v = props.get(k)
        if not _missing(v):
            m = _parse_height(v, "ft")  # (metres; a bare number is NYC's feet)
            if m is not None:
                return [m / FT]
    return []


def _underground(tags: Mapping[str, Any] | None) -> bool:
    """Whether the feature of ``tags`` (:func:`_tags`) is marked as wholly below the ground
    (Overture Maps' ``is_underground``: ``true``, or the text ``true``/``yes``/``1`` of a
    converted file; OpenStreetMap's ``location=underground``: an underground car park mapped
    as a building)."""
    value = _tag(tags, "is_underground")
    return value in ("true", "yes", "1") or _tag(tags, "location") == "underground"


def _repeated(city: City) -> int:
    """How many of the city's footprints repeat an earlier one's outline exactly."""
    seen: set[bytes] = set()
    repeated = 0
    for b in city.buildings:
        key = shapely.to_wkb(shapely.normalize(b.footprint))
        repeated += key in seen
        seen.add(key)
    return repeated


def _tag_notes(
    n_buildings: int, untagged: int, not_buildings: int, tagged: bool, no_footprint: int = 0
) -> list[str]:
    """The notes that say what the ``building`` tags made of the features (module docstring)."""
    notes = []
    if no_footprint:
        notes.append(
            f"{counted(no_footprint, 'GeoJSON feature')} tagged a building "
            f"{'is a point or a line' if no_footprint == 1 else 'are points or lines'}, "
            f"with no footprint, and {'was' if no_footprint == 1 else 'were'} skipped"
        )
    if not_buildings:
        notes.append(
            f"{counted(not_buildings, 'GeoJSON polygon')} tagged building=no (not a building, "
            f"as OpenStreetMap has it) {'was' if not_buildings == 1 else 'were'} skipped"
        )
    if untagged:
        notes.append(
            f"{counted(untagged, 'GeoJSON polygon')} without a building tag "
            f"{'was' if untagged == 1 else 'were'} skipped (the file tags "
            f"its buildings; {n_buildings} tagged)"
        )
    elif not tagged:
        notes.append(
            f"no GeoJSON polygon is tagged a building (a building property such as "
            f"building=yes), so {'its' if n_buildings == 1 else 'all'} "
            f"{counted(n_buildings, 'polygon')} without a building tag "
            f"{'was' if n_buildings == 1 else 'were'} taken as "
            f"{'a building' if n_buildings == 1 else 'buildings'}"
        )
    return notes


#: Pieces of an outline outside its parts thinner than this (m) are the parts' and the
#: outline's edges not quite meeting, not a piece of the building: a sliver marks every grid
#: cell it touches.
SLIVER_M = 0.5


def _outside_parts(
    outlines: list[tuple[Polygon, float | None]], of: list[int], parts: list[Polygon]
) -> tuple[list[tuple[Polygon, float | None]], list[int], int]:
    """The outline pieces (in metres; ``of``: the feature of each) less the area the 3-D parts
    cover, the feature of each piece left, and how many features were covered whole. What is
    left is opened by :data:`SLIVER_M` (:func:`_without_slivers`): no strip thinner than that
    is kept, on its own or on a thicker piece. Each outline is cut by the parts that meet it
    only (a spatial index: the union of every part, cut from every outline, took minutes on a
    city of thousands)."""
    tree = shapely.STRtree(parts)
    out: list[tuple[Polygon, float | None]] = []
    out_of: list[int] = []
    for (q, h), k in zip(outlines, of, strict=True):
        near = tree.query(q, predicate="intersects")
        if near.size == 0:
            rest = [q]
        else:
            rest = _without_slivers(q.difference(shapely.union_all([parts[i] for i in near])))
        out.extend((r, h) for r in rest)
        out_of.extend(k for _ in rest)
    return out, out_of, len(set(of) - set(out_of))


def _without_slivers(g: Any) -> list[Polygon]:
    """The polygons of ``g`` less every strip thinner than :data:`SLIVER_M`: its morphological
    opening (eroded by half of it, then dilated back, mitred so that square corners stay
    square, within ``g``). A piece kept whole when only part of it was thin kept that part
    too: an outline that its part misses by 1 m on one side and by 0.1 m on the others left a
    ring whose 0.1 m sides marked every grid cell along the part's edges at the outline's
    height."""
    core = g.buffer(-SLIVER_M / 2, join_style="mitre")
    if core.is_empty:
        return []
    opened = core.buffer(SLIVER_M / 2, join_style="mitre").intersection(g)
    return [r for r in shapely.get_parts(shapely.get_parts(opened))
            if isinstance(r, Polygon) and r.area > 0.0]  # fmt: skip


def _part_tag(tags: Mapping[str, Any] | None) -> bool:
    """Whether the feature of ``tags`` (:func:`_tags`) is an OpenStreetMap 3-D building part
    (a ``building:part`` property that is not empty nor ``no``)."""
    value = _tag(tags, "building:part")
    return value is not None and value not in _NOT_A_BUILDING


def _json_kind(value: Any) -> str:
    """The JSON name of a parsed value's type (array, string, number, …)."""
    if isinstance(value, list):
        return "array"
    if isinstance(value, str):
        return "string"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int | float):
        return "number"
    return "null" if value is None else type(value).__name__


_GEOMETRY_TYPES = (
    "Point", "MultiPoint", "LineString", "MultiLineString", "Polygon", "MultiPolygon",
    "GeometryCollection",
)  # fmt: skip
"""GeoJSON's geometry types (RFC 7946, 3.1)."""


def _check_feature(k: int, feature: Any) -> None:
    """Refuse feature ``k`` where it is not a feature with a GeoJSON geometry (or none): a
    number or a string in the list, a geometry that is not an object (a WKT string) or of no
    GeoJSON type, or a Polygon without coordinates. (Each was skipped without a word, as points
    and lines are, so that a building with its height went missing from the city and from its
    notes; so was a GeometryCollection of polygons, refused where its tags make it a building.)
    A feature without a geometry (``null``: an unlocated feature) is skipped as a point is."""
    if not isinstance(feature, Mapping):
        raise GatetraceError(
            f"GeoJSON feature {k} is not an object (got {type(feature).__name__}): each entry of "
            '\'features\' is a Feature, {"type": "Feature", "geometry": …, "properties": …}'
        )
    kind = feature.get("type")
    if kind is not None and kind != "Feature":
        # (a bare geometry or a nested collection has no "geometry" member, so it read as a
        # feature without one and was skipped: its building went missing without a note)
        what = (
            f"is a bare {kind} geometry, not a Feature"
            if kind in _GEOMETRY_TYPES
            else f"has type {kind!r}, not 'Feature'"
        )
        raise GatetraceError(
            f"GeoJSON feature {k} {what}: each entry of 'features' is a Feature, "
            '{"type": "Feature", "geometry": …, "properties": …} (a building\'s height is one of '
            "its properties)"
        )
    geom = feature.get("geometry")
    if geom is None:
        return
    if not isinstance(geom, Mapping):
        raise GatetraceError(
            f"GeoJSON feature {k} has a geometry that is not an object (got "
            f'{type(geom).__name__}): a GeoJSON geometry is {{"type": "Polygon", '
            '"coordinates": …}'
        )
    kind = geom.get("type")
    if kind not in _GEOMETRY_TYPES:
        raise GatetraceError(
            f"GeoJSON feature {k} has a geometry of type {kind!r}, which is none of GeoJSON's "
            f"({', '.join(_GEOMETRY_TYPES)}); buildings are Polygon or MultiPolygon features"
        )
    if kind in ("Polygon", "MultiPolygon") and not isinstance(geom.get("coordinates"), list):
        given = geom.get("coordinates")
        got = "" if given is None else f" (got {type(given).__name__})"
        raise GatetraceError(  # (it read as "a coordinate that is not a number (None)")
            f"GeoJSON feature {k} has a {kind} geometry without a 'coordinates' list{got}"
        )


def _plan_coordinates(kind: str, coords: list) -> list | str:
    """The coordinates of a Polygon or MultiPolygon with each position cut to its x and y
    (GeoJSON's positions may hold an altitude and more: one of 4 numbers, or rings mixing 2
    and 3, failed with numpy's and shapely's words), or what is wrong with their nesting,
    as a sentence's end (a ring given as a Polygon's coordinates, one list short, failed as
    "TypeError: 'int' object is not iterable")."""
    shape_of = (
        "are a list of rings, each a list of [x, y] positions"
        if kind == "Polygon"
        else "are a list of polygons, each a list of rings of [x, y] positions"
    )

    # (ring and polygon raise ValueError with what is wrong: caught once, below)
    def ring(r: Any, where: str) -> list:
        if not isinstance(r, list):
            raise ValueError(f"{where} is a {_json_kind(r)}, not a list of [x, y] positions")
        out = []
        for i, pos in enumerate(r):
            if not isinstance(pos, list):
                shallow = ", one level too shallow" if isinstance(pos, int | float | str) else ""
                raise ValueError(
                    f"{where} holds a {_json_kind(pos)} (item {i}), not [x, y] positions{shallow}"
                )
            if len(pos) < 2:
                raise ValueError(
                    f"{where} holds a position of {counted(len(pos), 'number')} (item {i}), not "
                    "[x, y]"
                )
            if any(isinstance(c, list) for c in pos[:2]):
                raise ValueError(f"{where} holds lists of positions (item {i}), one level too deep")
            out.append(pos[:2])
        return out

    def polygon(rings: Any, where: str) -> list:
        if not isinstance(rings, list):
            raise ValueError(f"{where} is a {_json_kind(rings)}, not a list of rings")
        return [
            ring(r, f"{where}'s ring {i}" if where else f"ring {i}") for i, r in enumerate(rings)
        ]

    try:
        if kind == "Polygon":
            return polygon(coords, "")
        return [polygon(rings, f"polygon {i}") for i, rings in enumerate(coords)]
    except ValueError as e:
        return f"{shape_of}, but {e}"


def _polygon_collection(feature: Any) -> bool:
    """Whether ``feature`` is a GeometryCollection of more than points and lines (polygons,
    or members that are not geometries), whose footprints the import does not read."""
    geom = feature.get("geometry") if isinstance(feature, Mapping) else None
    if not isinstance(geom, Mapping) or geom.get("type") != "GeometryCollection":
        return False
    members = geom.get("geometries")
    lines_or_points = ("Point", "MultiPoint", "LineString", "MultiLineString")
    return not isinstance(members, list) or not all(
        isinstance(m, Mapping) and m.get("type") in lines_or_points for m in members
    )


def _is_polygon(feature: Any) -> bool:
    """Whether ``feature`` is a feature with a Polygon or MultiPolygon geometry (the others,
    points and lines, are skipped)."""
    geom = feature.get("geometry") if isinstance(feature, Mapping) else None
    return isinstance(geom, Mapping) and geom.get("type") in ("Polygon", "MultiPolygon")


_NOT_A_BUILDING = ("no", "false", "0")
"""``building`` values that say a feature is not a building (OpenStreetMap: ``no``)."""


_HSTORE_PAIR = re.compile(r'"((?:[^"\\]|\\.)*)"\s*=>\s*"((?:[^"\\]|\\.)*)"')
"""One ``"key"=>"value"`` pair of an hstore text (GDAL's ``other_tags``), ``\\``-escaped."""


def _hstore(text: str) -> dict[str, str]:
    """The ``"key"=>"value",…`` pairs of GDAL's ``other_tags`` text as a dict (none where the
    text is not of that form)."""

    def unescape(t: str) -> str:
        return re.sub(r"\\(.)", r"\1", t)

    return {unescape(k): unescape(v) for k, v in _HSTORE_PAIR.findall(text)}


def _osm_tags(props: Mapping[str, Any]) -> Mapping[str, Any]:
    """A feature's properties with the OpenStreetMap tags that osmtogeojson's structured output
    (``flatProperties`` off) keeps in ``properties.tags`` read as properties (the
    top-level ones first): its building and height tags were read as missing. So are those
    that GDAL's OSM driver (``ogr2ogr`` of a ``.osm.pbf``) keeps in the ``other_tags`` text
    beside its fixed fields (``"height"=>"12","building:part"=>"yes"``), under the fields
    that have a value: heights and ``building:part`` tags were read as missing there too."""
    other = props.get("other_tags")
    if isinstance(other, str) and "=>" in other:
        fields = {k: v for k, v in props.items() if k != "other_tags" and v is not None}
        props = {**_hstore(other), **fields}
    tags = props.get("tags")
    if isinstance(tags, Mapping):
        props = {**tags, **{k: v for k, v in props.items() if k != "tags"}}
    return _case_folded(props)


#: Texts that say a value is not known, as exports from spreadsheets, CSV files and databases
#: write it ("NULL", "N/A"): read as missing, as null is (they were "not a number" errors).
_NO_VALUE_TEXT = frozenset({"null", "none", "n/a", "na", "unknown", "-"})


def _missing(value: Any) -> bool:
    """Whether a property's value says nothing: null, text that is empty or blank, or a text
    of :data:`_NO_VALUE_TEXT` in any case."""
    if value is None:
        return True
    return isinstance(value, str) and (not value.strip() or value.strip().lower() in _NO_VALUE_TEXT)


def _case_folded(props: Mapping[str, Any]) -> Mapping[str, Any]:
    """``props`` with each property also under its lower-case name where that name is not
    there or :func:`_missing` (GIS exports write ``HEIGHT``, ``Height``, ``BUILDING``,
    ``Building:Levels``: they were read as missing). The lower-case spelling comes first;
    of the others, the first in the file's order with a value."""
    out = dict(props)
    for k, v in props.items():
        low = k.lower() if isinstance(k, str) else k
        if low != k and _missing(out.get(low)) and not _missing(v):
            out[low] = v
    return out


def _spelt(props: Mapping[str, Any], key: str) -> str:
    """The name that the value of ``props[key]`` has in the file (``HEIGHT`` for ``height``
    where :func:`_case_folded` took it from there)."""
    v = props.get(key)
    return next((k for k, w in props.items() if w is v and str(k).lower() == key), key)


def _tags(feature: Any) -> Mapping[str, Any] | None:
    """The feature's properties read as :func:`_osm_tags` reads them (osmtogeojson's
    ``properties.tags`` and GDAL's ``other_tags`` as properties); None where it has no
    properties object. (Read once a feature: the ``other_tags`` text is parsed to read them.)"""
    props = feature.get("properties") if isinstance(feature, Mapping) else None
    return _osm_tags(props) if isinstance(props, Mapping) else None


def _tag(tags: Mapping[str, Any] | None, key: str) -> str | None:
    """The property ``key`` of a feature's ``tags`` (:func:`_tags`) as lower-case text, None
    where it has none (or an empty one)."""
    if tags is None or tags.get(key) is None:
        return None
    return str(tags[key]).strip().lower() or None


def _building_tag(tags: Mapping[str, Any] | None) -> bool | None:
    """None if the feature of ``tags`` (:func:`_tags`) has no ``building`` property (or an
    empty one); else whether it marks a building (OpenStreetMap's ``"building": "no"`` does
    not)."""
    value = _tag(tags, "building")
    return None if value is None else value not in _NOT_A_BUILDING


LOCAL_CRS = "local"
"""The ``crs`` (argument, or a legacy ``crs`` member's name) of coordinates already in metres."""

MAX_COORDINATE = 1e12
"""Largest coordinate magnitude a GeoJSON footprint may have, in its CRS's unit (the earth's
circumference is 4e7 m): larger is a damaged file, and overflowed GEOS's fit to the square."""

MAX_LONLAT_SPAN_DEG = 0.5
"""A file taken as longitude/latitude may span at most this many degrees (about 55 km)."""


#: Coordinates beyond this (in the file's unit) are a map projection's, not a frame made for
#: the site: where the file names no CRS, a note says they were taken as metres.
PROJECTED_BEYOND = 1e5


def _crs_overridden(crs: str | None, data: Mapping[str, Any]) -> str | None:
    """The note for a ``crs`` given over a legacy ``crs`` member that names another CRS (the
    member was ignored without a word); None where none is given, the member names none or
    the same one."""
    if crs is None:
        return None
    try:
        member = _named_crs(data)
    except GatetraceError:  # (one that names no CRS: the given one stands, as documented)
        return None
    if member is None or member.strip().lower() == crs.strip().lower():
        return None
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    def read(name: str) -> Any:
        if name.strip().lower() == LOCAL_CRS:
            return LOCAL_CRS
        try:
            return CRS.from_user_input(name)
        except CRSError:
            return None

    given, theirs = read(crs), read(member)
    if given is not None and theirs is not None and given == theirs:
        return None
    return (
        f"the GeoJSON's coordinates were read in the CRS {crs!r} given (--crs or geojson_crs), "
        f"not in the CRS {member!r} that the file's legacy crs member names"
    )


def _unnamed_metres(polys: list[Polygon], crs: str | None) -> str | None:
    """The note for coordinates that no CRS names and that are no longitude / latitude but a
    map projection's (beyond :data:`PROJECTED_BEYOND`), taken as metres as they are; None
    otherwise. (Web Mercator, EPSG:3857, as web maps export it, was read as metres without a
    word: a site 1.3 times its size at New York's latitude, 1.6 at London's.)"""
    if crs is not None:
        return None
    x0, y0, x1, y1 = shapely.total_bounds(shapely.GeometryCollection(polys))
    if -180 <= x0 and x1 <= 180 and -90 <= y0 and y1 <= 90:  # (read as lon/lat)
        return None
    if max(abs(x0), abs(x1), abs(y0), abs(y1)) <= PROJECTED_BEYOND:
        return None
    return (
        f"the GeoJSON names no CRS, so its coordinates (x {x0:.6g} to {x1:.6g}, y {y0:.6g} to "
        f"{y1:.6g}) were taken as metres as they are; if they are another CRS's (Web "
        "Mercator, EPSG:3857, or one in feet), name it (--crs, or --env-set geojson_crs=… "
        "where a command takes env settings; 'local' for metres as they are)"
    )


def _label(k: int, feature: Any) -> str:
    """How an error or a note names feature ``k``: its index, and its id where it has one
    (the feature's ``id``, else an ``id`` or ``@id`` property)."""
    props = feature.get("properties") if isinstance(feature, Mapping) else None
    ident = feature.get("id") if isinstance(feature, Mapping) else None
    if ident is None and isinstance(props, Mapping):
        ident = next((props[k] for k in ("id", "@id") if not _missing(props.get(k))), None)
    if isinstance(ident, str | int) and not isinstance(ident, bool) and len(str(ident)) <= 60:
        return f"feature {k} (id {ident!r})"
    return f"feature {k}"


def _strays(
    polys: list[Polygon], of: list[int], name_of: Callable[[int], str], limit: float, lonlat: bool
) -> str | None:
    """The sentence that names the footprints far from the others (more than ``limit`` from
    the median of the footprints' centres, in the coordinates' unit) where the others span
    ``limit`` or less and the far ones are fewer than half of them, and where the others lie
    (the centre of their bounds):
    a stray feature, as an export that wrote a footprint at (0, 0) ('null island') has; None
    where there are none, or the others spread as far (a site too large, not a stray).
    ``of``: the feature of each footprint, named by ``name_of`` (called for the far ones
    only)."""
    bounds = shapely.bounds(np.array(polys, dtype=object))
    centres = np.column_stack(
        [(bounds[:, 0] + bounds[:, 2]) / 2, (bounds[:, 1] + bounds[:, 3]) / 2]
    )
    middle = np.median(centres, axis=0)
    far = np.abs(centres - middle).max(axis=1) > limit
    if not far.any() or 2 * far.sum() >= len(polys):  # (half or more: no strays)
        return None
    rest = bounds[~far]
    rx0, ry0, rx1, ry1 = rest[:, 0].min(), rest[:, 1].min(), rest[:, 2].max(), rest[:, 3].max()
    span = max(rx1 - rx0, ry1 - ry0)
    if span > limit:
        return None
    unit = "°" if lonlat else " m"

    def at(x: float, y: float) -> str:
        if lonlat:
            return f"lon {x:.5f}, lat {y:.5f}"
        return f"x {x:,.0f}, y {y:,.0f}"

    shown: dict[int, str] = {}  # (a feature's first far piece)
    for i in np.flatnonzero(far):
        if of[i] not in shown:
            shown[of[i]] = f"{name_of(of[i])} at {at(*centres[i])}"
    listed = list(shown.values())
    text = "; ".join(listed[:5]) + (f"; and {len(listed) - 5} more" if len(listed) > 5 else "")
    one = len(listed) == 1
    return (
        f"{text} {'lies' if one else 'lie'} far from the other features, which span "
        f"{span:.3g}{unit} around {at((rx0 + rx1) / 2, (ry0 + ry1) / 2)}: "
        f"{'a stray feature' if one else 'stray features'} (one at 0, 0, 'null island', is a "
        "common export fault); remove "
        f"{'it' if one else 'them'} from the file"
    )


def _project(
    polys: list[tuple[Polygon, float]],
    crs: str | None,
    of: list[int] | None = None,
    name_of: Callable[[int], str] | None = None,
) -> list[tuple[Polygon, float]]:
    """``polys`` in metres (see the module docstring); ``of``: the feature of each, and
    ``name_of``: how an error names a feature (:func:`_label`)."""
    if crs is not None and crs.strip().lower() == LOCAL_CRS:
        return polys
    allb = shapely.total_bounds(shapely.GeometryCollection([p for p, _ in polys]))
    degrees = -180 <= allb[0] and allb[2] <= 180 and -90 <= allb[1] and allb[3] <= 90
    if crs is not None and "CRS84" in crs.upper() and degrees:
        # GeoJSON's own lon/lat: read as detected. On coordinates that are not degrees it is
        # refused below as any lon/lat CRS is (it was dropped, so they were read as metres)
        crs = None
    lonlat = crs is None and degrees
    if crs is None and not lonlat:
        return polys
    span = max(allb[2] - allb[0], allb[3] - allb[1])
    from pyproj import CRS, Transformer
    from pyproj.exceptions import CRSError

    try:
        src = CRS.from_user_input(crs) if crs else CRS.from_epsg(4326)
    except CRSError:
        raise GatetraceError(f"unknown coordinate reference system {crs!r}") from None
    if not (src.is_geographic or src.is_projected):  # heights, earth-centred x, y, z, …
        kind = src.type_name.removesuffix(" CRS").lower()
        raise GatetraceError(
            f"the GeoJSON's CRS {crs!r} is a{'n' if kind[:1] in 'aeiou' else ''} {kind} CRS, "
            "not one of plan coordinates (longitude / latitude or a projection such as "
            "EPSG:32618); name the CRS they are in (--crs or geojson_crs), or 'local' for "
            "metres as they are"
        )
    extent = (
        f"x {allb[0]:.6g} to {allb[2]:.6g}, y {allb[1]:.6g} to {allb[3]:.6g}"  # (lon, lat order)
    )
    # a stray footprint of lon/lat, detected (src: EPSG:4326) or named, is named here (null
    # island, one at 0, 0, refused the file with no name); a projected CRS's, by the fit
    stray = None
    if degrees and src.is_geographic and span > MAX_LONLAT_SPAN_DEG and of and name_of:
        stray = _strays([p for p, _ in polys], of, name_of, MAX_LONLAT_SPAN_DEG, True)
    if stray:
        in_crs = f" (CRS {crs!r})" if crs else ""
        raise GatetraceError(
            f"the GeoJSON's longitude / latitude coordinates{in_crs} span {span:.3g}° "
            f"(over {span * 111:,.0f} km), far more than a city block: {stray}"
        )
    if lonlat and span > MAX_LONLAT_SPAN_DEG:
        raise GatetraceError(
            "the GeoJSON's coordinates all lie within ±180 / ±90, so they would be read as "
            f"longitude / latitude, but they span {span:.3g}° (over {span * 111:,.0f} km), far "
            "more than a city block; if they are metres, say so with a legacy crs member "
            '{"type": "name", "properties": {"name": "local"}} (or crs="local": --crs local '
            "for the city and wind commands, --env-set geojson_crs=local for train, demo and "
            "run)"
        )
    if src.is_geographic and not degrees:  # e.g. a crs member that says EPSG:4326 on metres
        raise GatetraceError(
            f"the GeoJSON's CRS {crs!r} is longitude / latitude, but its coordinates ({extent}) "
            "are not degrees; name the CRS they are in (--crs or geojson_crs, e.g. EPSG:32618), "
            "or 'local' for metres as they are"
        )
    failed = GatetraceError(
        f"the GeoJSON's coordinates ({extent}) cannot be projected from the CRS "
        f"{crs or 'EPSG:4326'!r} to metres (outside the area it covers?); name the CRS they "
        "are in (--crs or geojson_crs), or 'local' for metres as they are"
    )
    try:
        to_ll = Transformer.from_crs(src, CRS.from_epsg(4326), always_xy=True)
        lon0, lat0 = to_ll.transform((allb[0] + allb[2]) / 2, (allb[1] + allb[3]) / 2)
        if not (math.isfinite(lon0) and abs(lat0) < 90.0):  # (NaN fails too)
            raise failed
        local = CRS.from_proj4(
            f"+proj=tmerc +lat_0={lat0} +lon_0={lon0} +k=1 +x_0=0 +y_0=0 +datum=WGS84 +units=m"
        )
        tr = Transformer.from_crs(src, local, always_xy=True)
    except CRSError:
        raise failed from None

    def fn(xy: np.ndarray) -> np.ndarray:
        return np.column_stack(tr.transform(xy[:, 0], xy[:, 1]))

    moved = shapely.transform(_geometries(polys), fn)  # (one call: PROJ's per point)
    if not (np.isfinite(shapely.get_coordinates(moved)).all() and (shapely.area(moved) > 0).all()):
        raise failed
    return [(p, h) for p, (_, h) in zip(moved, polys, strict=True)]


def _geometries(polys: list[tuple[Polygon, float | None]]) -> np.ndarray:
    """The footprints of ``polys`` as one array, for shapely's calls on many geometries."""
    return np.fromiter((p for p, _ in polys), dtype=object, count=len(polys))


def _fit(
    polys: list[tuple[Polygon, float]],
    fit: str,
    size: float,
    ceiling: float,
    name: str,
    of: list[int] | None = None,
    kept_of: list[int] | None = None,
    name_of: Callable[[int], str] | None = None,
) -> City:
    """The city of the footprints ``polys`` fitted to the square; where ``of`` gives the
    feature of each, ``kept_of`` is given that of each building kept, and ``name_of``: how an
    error names a feature (:func:`_label`)."""
    x0, y0, x1, y1 = shapely.total_bounds(shapely.GeometryCollection([p for p, _ in polys]))
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    scale = size / max(x1 - x0, y1 - y0) if fit == "scale" else 1.0
    square = shapely.box(0.0, 0.0, size, size)
    buildings = []
    dropped = cut = 0
    cut_m2 = 0.0
    a, xoff, yoff = scale, size / 2 - scale * cx, size / 2 - scale * cy

    def move(xy: np.ndarray) -> np.ndarray:  # (shapely's affine_transform's own arithmetic)
        x, y = xy.T
        return np.stack([a * x + 0 * y + xoff, 0 * x + a * y + yoff]).T

    # (moved, snapped and clipped in one call each over all footprints: one call per footprint
    # was most of a large site's import, the same GEOS operations on the same coordinates)
    snapped_all = shapely.set_precision(shapely.transform(_geometries(polys), move), 0.01)
    clipped = shapely.intersection(snapped_all, square)
    snapped_m2 = shapely.area(snapped_all)
    for i, (_, h) in enumerate(polys):
        q = clipped[i]
        parts = [q] if isinstance(q, Polygon) else list(getattr(q, "geoms", []))
        kept = [
            Building(part, h) for part in parts if isinstance(part, Polygon) and part.area >= 1.0
        ]
        dropped += not kept
        # (a footprint across the square's edge lost its part outside without a word: a site
        # a little larger than the square showed whole, its edge buildings thinner than built)
        lost = snapped_m2[i] - sum(b.footprint.area for b in kept)
        if kept and lost >= 1.0:  # (as a piece under 1 m² is dropped: no rounding)
            cut += 1
            cut_m2 += lost
        buildings.extend(kept)
        if of is not None and kept_of is not None:
            kept_of.extend(of[i] for _ in kept)
    stray = None
    if (dropped or not buildings) and of and name_of:  # (one at 0, 0 took the square away)
        stray = _strays([p for p, _ in polys], of, name_of, size, False)
    if not buildings and stray:
        raise GatetraceError(
            f"no GeoJSON building lies inside the {size:g} m flight square after fitting "
            f"({fit}), as the footprints span {x1 - x0:,.0f} × {y1 - y0:,.0f} m: {stray}"
        )
    if not buildings:  # (it gave no span: a lon/lat site read with --crs local was "under 1 m²")
        raise GatetraceError(
            f"no GeoJSON building lies inside the {size:g} m flight square after fitting "
            f"({fit}): all {len(polys)} footprints fall outside it or under 1 m² (they span "
            f"{x1 - x0:.3g} × {y1 - y0:.3g} m before the fit: coordinates in degrees or feet "
            "read as metres make a site far smaller or larger than it is; check its CRS, --crs "
            "or geojson_crs)"
        )
    notes = ()
    if dropped:
        notes = (
            f"fitting to the {size:g} m square ({fit}) dropped {dropped} of {len(polys)} GeoJSON "
            "building footprints (outside the square or under 1 m² after clipping; the "
            f"footprints span {x1 - x0:,.0f} × {y1 - y0:,.0f} m: if the site is smaller, check "
            "its CRS, --crs or geojson_crs, as coordinates in feet read as metres make it 3.28 "
            "times its size)" + (f"; {stray}" if stray else ""),
        )
    if cut:
        notes = (
            *notes,
            f"fitting to the {size:g} m square ({fit}) cut {cut} of {len(polys)} GeoJSON "
            f"building footprints at its edge ({cut_m2:,.0f} m² of them lie outside it and are "
            f"left out; the footprints span {x1 - x0:,.0f} × {y1 - y0:,.0f} m before the fit)",
        )
    return City(
        buildings=tuple(buildings),
        size_m=size,
        ceiling_m=ceiling,
        towers=default_towers(size),
        coverage_radius_m=COVERAGE_RADIUS_M,
        name=name,
        notes=notes,
    )


#: The first bytes of the binary files a site's footprints come in, and what to do with each.
_MAGIC = (
    (b"\x1f\x8b", "gzip-compressed data: decompress it first (gunzip, or gzip -dk FILE)"),
    (b"PK\x03\x04", "a zip archive (a zipped shapefile or GeoJSON?): extract it first, and "
     "convert a shapefile, ogr2ogr -f GeoJSON site.geojson FILE.shp"),
    (b"\x00\x00\x27\x0a", "an Esri shapefile: convert it, ogr2ogr -f GeoJSON site.geojson "
     "FILE.shp"),
    (b"SQLite format 3\x00", "a GeoPackage or SQLite database: convert it, ogr2ogr -f GeoJSON "
     "site.geojson FILE"),
    (b"PAR1", "a Parquet file (Overture Maps' GeoParquet?): download GeoJSON (overturemaps "
     "download -f geojson) or convert it, ogr2ogr -f GeoJSON site.geojson FILE"),
)  # fmt: skip


def _binary_kind(path: Path) -> str | None:
    """What binary file ``path`` is, by its first bytes (:data:`_MAGIC`), as the end of a
    sentence that says how to make GeoJSON of it; None where it is none of them."""
    try:
        with open(path, "rb") as f:
            head = f.read(16)
    except OSError:
        return None
    return next((what for magic, what in _MAGIC if head.startswith(magic)), None)


def _a_sequence(path: Path) -> bool:
    """Whether the file's first line (past an RFC 8142 record separator) is a GeoJSON
    Feature of its own: a GeoJSON text sequence, one Feature a line."""
    try:
        with open(path, encoding="utf-8-sig") as f:
            first = f.readline(1_000_000).lstrip("\x1e").strip()
        value = json.loads(first)
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return False
    return isinstance(value, dict) and value.get("type") == "Feature"


def load_geojson(path: str | Path, **kwargs: Any) -> City:
    """Read a GeoJSON file and build its :class:`City` (keywords as :func:`city_from_geojson`)."""
    p = Path(path)
    if p.is_dir():
        raise GatetraceError(f"GeoJSON file {str(p)!r} is a folder, not a file")
    if not p.is_file():
        if p.suffix.lower() not in (".geojson", ".json"):  # a misspelt built-in name, say
            raise GatetraceError(
                f"no city {str(p)!r}: the built-in cities are 'manhattan' and 'small', and no "
                "GeoJSON file of that name exists"
            )
        raise GatetraceError(f"GeoJSON file {str(p)!r} does not exist")
    try:
        data = json.loads(p.read_text(encoding="utf-8-sig"))  # (a BOM, as Windows tools write)
    except OSError as exc:  # (unreadable: permissions, an I/O error)
        raise GatetraceError(f"cannot read GeoJSON file {str(p)!r} ({exc.strerror})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        # (it named the file without its folder, where the other errors name the path)
        kind = _binary_kind(p)
        if kind is not None:  # (it read "not valid JSON ('utf-8' codec can't decode …)")
            raise GatetraceError(
                f"GeoJSON file {str(p)!r} is not GeoJSON text but {kind}"
            ) from None
        if isinstance(exc, json.JSONDecodeError) and _a_sequence(p):
            raise GatetraceError(  # (it read "not valid JSON (Extra data: line 2 column 1 …)")
                f"GeoJSON file {str(p)!r} is a GeoJSON text sequence (one Feature a line, as "
                "ogr2ogr's GeoJSONSeq writes), not one GeoJSON object; convert it to a "
                "FeatureCollection, e.g. ogr2ogr -f GeoJSON site.geojson FILE"
            ) from None
        raise GatetraceError(f"GeoJSON file {str(p)!r} is not valid JSON ({exc})") from None
    except (MemoryError, RecursionError):  # a huge file, or arrays nested thousands deep
        size = p.stat().st_size
        raise GatetraceError(
            f"{p.name} ({size / 1e6:.1f} MB) is too large or too deeply nested to read; cut "
            "it to the site (e.g. a smaller OpenStreetMap extract)"
        ) from None
    kwargs.setdefault("name", p.stem)
    return city_from_geojson(data, **kwargs)
