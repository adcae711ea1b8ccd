"""Follow-ups of the city review: what docs/city.md says of the built-in cities and sites."""

from __future__ import annotations

import json
from unittest import mock

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from gatetrace.city.geojson import city_from_geojson, load_geojson
from gatetrace.city.grid import build_grid
from gatetrace.city.manhattan import ManhattanConfig, manhattan_city
from gatetrace.city.model import CEILING_M, Building, City
from gatetrace.errors import GatetraceError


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


def _box(x0: float, y0: float, x1: float, y1: float) -> list[list[float]]:
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]


def _feature(ring: list[list[float]], height: float = 20.0) -> dict:
    return {"type": "Feature", "properties": {"height": height},
            "geometry": {"type": "Polygon", "coordinates": [ring]}}  # fmt: skip


@pytest.mark.parametrize(
    ("entry", "match"),
    [
        # a bare geometry: read as a feature without a geometry, skipped without a note
        ({"type": "Polygon", "coordinates": [_box(300, 300, 400, 400)]},
         r"^GeoJSON feature 2 is a bare Polygon geometry, not a Feature: "),
        ({"type": "MultiPolygon", "coordinates": [[_box(300, 300, 400, 400)]]},
         r"^GeoJSON feature 2 is a bare MultiPolygon geometry, not a Feature: "),
        ({"type": "FeatureCollection", "features": [_feature(_box(300, 300, 400, 400))]},
         r"^GeoJSON feature 2 has type 'FeatureCollection', not 'Feature': "),
    ],
)  # fmt: skip
def test_an_entry_of_features_that_is_no_feature_is_one_error_not_a_lost_building(
    entry, match
) -> None:
    feats = [_feature(_box(100, 100, 150, 150)), _feature(_box(800, 800, 850, 850)), entry]
    with pytest.raises(GatetraceError, match=match):
        city_from_geojson({"type": "FeatureCollection", "features": feats})


def test_a_file_of_bare_geometries_says_so_not_that_it_holds_no_polygons() -> None:
    bare = {"type": "Polygon", "coordinates": [_box(300, 300, 400, 400)]}
    with pytest.raises(GatetraceError, match=r"feature 0 is a bare Polygon geometry"):
        city_from_geojson({"type": "FeatureCollection", "features": [bare]})


def test_a_feature_without_a_type_or_a_geometry_is_still_read_or_skipped() -> None:
    # (lenient as before: a sloppy feature without "type" is read, one without a geometry
    # skipped, as docs/city.md says)
    sloppy = _feature(_box(300, 300, 400, 400), 30.0)
    del sloppy["type"]
    feats = [_feature(_box(100, 100, 150, 150)), sloppy, {"type": "Feature", "geometry": None}]
    city = city_from_geojson({"type": "FeatureCollection", "features": feats})
    assert sorted(b.height_m for b in city.buildings) == [20.0, 30.0]


@pytest.mark.parametrize(("res", "height"), [(2.0, 60.99), (5.0, 62.0), (5.0, 58.0)])
def test_no_route_over_a_wall_that_reaches_the_ceiling(res: float, height: float) -> None:
    # the top layer's centre (61 m at 2 m, 62.5 m at 5 m) lies above the 60.96 m ceiling: a
    # wall between the ceiling and it was "free" there, and the route check passed
    wall = Building(shapely.box(90.0, 0.0, 110.0, 200.0), height)
    city = City(buildings=(wall,), size_m=200.0, name=f"wall-{height}")
    grid = build_grid(city, res, use_cache=False)
    start, target = (15.0, 15.0, 30.0), (185.0, 185.0, 30.0)
    if height >= CEILING_M:
        with pytest.raises(GatetraceError, match="no free route below the ceiling"):
            grid.check_route(start, target, "start sw / target ne")
    else:  # (a wall below the ceiling is overflown, in the top layer too)
        grid.check_route(start, target, "start sw / target ne")


def test_a_fit_that_leaves_no_building_gives_the_span_and_names_the_crs() -> None:
    # degrees read as metres: every footprint under 1 m², and the error said no more
    deg = [
        [-73.99 + dx, 40.75 + dy] for dx, dy in [(0, 0), (1e-3, 0), (1e-3, 1e-3), (0, 1e-3), (0, 0)]
    ]
    with pytest.raises(GatetraceError) as err:
        city_from_geojson({"type": "FeatureCollection", "features": [_feature(deg)]}, crs="local")
    assert "(they span 0.001 × 0.001 m before the fit" in str(err.value)
    assert "--crs or geojson_crs" in str(err.value)


def _site(*boxes: tuple[float, float, float, float], **props) -> dict:
    return {
        "type": "FeatureCollection",
        "crs": {"type": "name", "properties": {"name": "local"}},
        "features": [
            {"type": "Feature", "properties": {"height": 10, **props},
             "geometry": {"type": "Polygon", "coordinates": [_box(*b)]}}
            for b in boxes
        ],
    }  # fmt: skip


def test_a_footprint_cut_at_the_squares_edge_is_noted() -> None:
    # the site spans 400 m: the 300 m square (x 50..350) cuts the two end buildings; they lost
    # 50 × 20 m each outside it without a note (only footprints dropped whole were counted)
    city = city_from_geojson(_site((0, 0, 100, 20), (180, 0, 220, 20), (300, 0, 400, 20)),
                             size_m=300.0)  # fmt: skip
    assert len(city.buildings) == 3
    assert city.notes[0] == (
        "fitting to the 300 m square (clip) cut 2 of 3 GeoJSON building footprints at its edge "
        "(2,000 m² of them lie outside it and are left out; the footprints span 400 × 20 m "
        "before the fit)"
    )
    # inside the square, or scaled into it: nothing is cut
    for fit, size in (("clip", 914.4), ("scale", 300.0)):
        notes = city_from_geojson(
            _site((0, 0, 100, 20), (300, 0, 400, 20)), size_m=size, fit=fit
        ).notes
        assert not any("at its edge" in n for n in notes)


def test_the_picture_of_a_one_building_site_says_1_building() -> None:
    from matplotlib.figure import Figure

    from gatetrace.city.plot import plot_city

    city = city_from_geojson(_site((0, 0, 40, 40)), size_m=300.0)
    ax = Figure().subplots()
    plot_city(build_grid(city, 5.0, use_cache=False), ax)
    assert ax.get_title() == "geojson: 1 building, ceiling 60.96 m"


def _at(x: float, y: float, crs: dict | None = None) -> dict:
    data = _site((x, y, x + 40, y + 40))
    del data["crs"]
    return data if crs is None else {**data, "crs": crs}


def test_projected_coordinates_that_no_crs_names_are_noted_as_taken_for_metres() -> None:
    # Web Mercator of New York, as a web map exports it: read as metres (1.3 times the site's
    # size) without a word
    notes = city_from_geojson(_at(-8236000, 4975000)).notes
    assert notes[0].startswith(
        "the GeoJSON names no CRS, so its coordinates (x -8.236e+06 to -8.23596e+06, y "
        "4.975e+06 to 4.97504e+06) were taken as metres as they are; if they are another CRS's "
        "(Web Mercator, EPSG:3857, or one in feet), name it (--crs"
    )
    # a CRS named (by the call or the file), a frame drawn for the site, or lon/lat: no note
    local = {"type": "name", "properties": {"name": "local"}}
    for data, crs in (
        (_at(-8236000, 4975000), "local"),
        (_at(-8236000, 4975000), "EPSG:3857"),
        (_at(-8236000, 4975000, local), None),
        (_at(2000, 3000), None),
    ):
        notes = city_from_geojson(data, crs=crs).notes
        assert not any("names no CRS" in n for n in notes)
    lonlat = {
        "type": "FeatureCollection",
        "features": [{"type": "Feature", "properties": {"height": 10}, "geometry": {
            "type": "Polygon", "coordinates": [_box(-73.99, 40.75, -73.9895, 40.7504)]}}],
    }  # fmt: skip
    assert not any("names no CRS" in n for n in city_from_geojson(lonlat).notes)


def test_a_site_a_centimetre_wider_than_the_square_is_not_noted_as_cut() -> None:
    # (its edge buildings lose 5 mm strips, 0.1 m² each: rounding, not a cut)
    city = city_from_geojson(_site((0, 0, 20, 20), (280.01, 0, 300.01, 20)), size_m=300.0)
    assert len(city.buildings) == 2
    assert not any("at its edge" in n for n in city.notes)


def test_the_other_tags_of_gdals_osm_driver_are_read_as_properties() -> None:
    # ogr2ogr's multipolygons layer of an .osm.pbf: building is a field of its own, the height
    # and building:part tags are in the other_tags text; they were read as missing, so the
    # buildings had no height and the tower part was skipped as an untagged polygon
    def feature(box, building=None, other_tags=None, landuse=None):
        props = {"osm_id": None, "osm_way_id": "1", "building": building, "landuse": landuse,
                 "other_tags": other_tags}  # fmt: skip
        return {"type": "Feature", "properties": props,
                "geometry": {"type": "Polygon", "coordinates": [_box(*box)]}}  # fmt: skip

    data = {"type": "FeatureCollection", "crs": {"type": "name", "properties": {"name": "local"}},
            "features": [
                feature((0, 0, 40, 40), "yes", '"height"=>"40 ft","name"=>"A \\"B\\" C"'),
                feature((100, 0, 140, 40), "yes", '"building:levels"=>"4"'),
                feature((200, 0, 260, 60), "office", '"height"=>"15"'),
                feature((220, 20, 240, 40), None, '"building:part"=>"yes","height"=>"80"'),
                feature((0, 100, 300, 200), landuse="construction"),
            ]}  # fmt: skip
    city = city_from_geojson(data)
    heights = sorted(round(b.height_m, 3) for b in city.buildings)
    assert heights == [12.0, 12.192, 15.0, 80.0]
    assert any("1 GeoJSON building:part feature" in n for n in city.notes)
    assert any("1 GeoJSON polygon without a building tag was skipped" in n for n in city.notes)
    # a field with a value comes first; other_tags that is no hstore text is left alone
    data["features"][2]["properties"]["other_tags"] = '"height"=>"15","building"=>"no"'
    data["features"][1]["properties"]["other_tags"] = "levels: 4"
    with pytest.raises(GatetraceError, match="1 of 4 GeoJSON buildings have no height"):
        city_from_geojson(data)


@pytest.mark.parametrize(
    ("data", "got"),
    [
        ({"type": "MultiPolygon", "coordinates": []}, "got a bare MultiPolygon geometry"),
        ({"type": "Topology", "objects": {}}, "got a TopoJSON Topology: convert it to GeoJSON"),
        ({"type": "featurecollection", "features": []}, "got type 'featurecollection'$"),
        ({"features": []}, "got an object without a 'type'$"),
        ([{"type": "Feature"}], "got a JSON array$"),
        ("site", "got a JSON string$"),
    ],
)
def test_input_that_is_no_feature_collection_says_what_it_is(data, got) -> None:
    # (each was "GeoJSON input must be a FeatureCollection or a Feature", no more)
    with pytest.raises(GatetraceError, match=f"must be a FeatureCollection or a Feature, {got}"):
        city_from_geojson(data)


def test_a_footprint_given_twice_is_noted() -> None:
    # the same outline twice (once drawn from another vertex, the other way round) was two
    # buildings without a word
    data = _site((0, 0, 40, 40), (100, 0, 140, 40))
    again = [[40, 0], [0, 0], [0, 40], [40, 40], [40, 0]]
    data["features"].append({**data["features"][0], "properties": {"height": 30},
                             "geometry": {"type": "Polygon", "coordinates": [again]}})  # fmt: skip
    city = city_from_geojson(data)
    assert len(city.buildings) == 3
    assert (
        "1 GeoJSON building footprint repeats another's outline exactly (a feature given twice, "
        "as where two overlapping extracts are joined): counted among the buildings, the taller "
        "of them stands"
    ) in city.notes
    x, y = city.buildings[0].footprint.centroid.coords[0]
    grid = build_grid(city, 2.0, use_cache=False)
    assert grid.height_at(np.array([x]), np.array([y]))[0] == 30.0
    assert not any("repeat" in n for n in city_from_geojson(_site((0, 0, 40, 40))).notes)


def test_a_geojson_text_sequence_or_an_esri_json_file_is_named(tmp_path) -> None:
    features = _site((0, 0, 40, 40), (100, 0, 140, 40))["features"]
    seq = tmp_path / "site.geojsonl.json"
    for rs in ("\x1e", ""):  # (RFC 8142's record separator, or none: GDAL's GeoJSONSeq)
        seq.write_text("".join(f"{rs}{json.dumps(f)}\n" for f in features))
        with pytest.raises(GatetraceError, match=r"is a GeoJSON text sequence \(one Feature a"):
            load_geojson(seq)
    (tmp_path / "two.json").write_text('{"a": 1}\n{"b": 2}\n')  # (other JSON lines: as before)
    with pytest.raises(GatetraceError, match=r"is not valid JSON \(Extra data"):
        load_geojson(tmp_path / "two.json")
    esri = {"geometryType": "esriGeometryPolygon", "spatialReference": {"wkid": 102100},
            "features": [{"attributes": {"HEIGHT": 12},
                          "geometry": {"rings": [_box(0, 0, 9, 9)]}}]}  # fmt: skip
    with pytest.raises(GatetraceError, match=r"got an Esri JSON feature set \(ArcGIS's f=json"):
        city_from_geojson(esri)


def _each(*props: dict) -> dict:
    """A site of 20 m squares 60 m apart, one a feature of each ``props`` (metres, local)."""
    return {
        "type": "FeatureCollection",
        "crs": {"type": "name", "properties": {"name": "local"}},
        "features": [
            {"type": "Feature", "properties": p,
             "geometry": {"type": "Polygon", "coordinates": [_box(60 * i, 0, 60 * i + 20, 20)]}}
            for i, p in enumerate(props)
        ],
    }  # fmt: skip


def _heights(city: City) -> list[float]:
    return [b.height_m for b in sorted(city.buildings, key=lambda b: b.footprint.bounds[0])]


def test_property_names_in_another_case_are_read() -> None:
    # GIS exports write HEIGHT, Height, BUILDING, Building:Levels: read as missing before
    city = city_from_geojson(
        _each({"HEIGHT": 12}, {"Height": "20 m"}, {"Building:Levels": 4}, {"EST_HEIGHT": 7})
    )
    assert _heights(city) == [12.0, 20.0, 12.0, 7.0]
    tagged = city_from_geojson(_each({"BUILDING": "yes", "HEIGHT": 9}, {"HEIGHT": 5}))
    assert _heights(tagged) == [9.0]  # (BUILDING tags the file: the untagged one is skipped)
    assert city_from_geojson(_each({"BUILDING": "No", "HEIGHT": 9}, {"HEIGHT": 5})).notes[0] == (
        "1 GeoJSON polygon tagged building=no (not a building, as OpenStreetMap has it) was skipped"
    )
    # the lower-case name comes first; where it is missing, the first other spelling with one
    assert _heights(city_from_geojson(_each({"HEIGHT": 9, "height": 5}))) == [5.0]
    assert _heights(city_from_geojson(_each({"height": None, "Height": 8, "HEIGHT": 9}))) == [8.0]
    # a bad value is named as the file spells it
    with pytest.raises(GatetraceError, match=r"^GeoJSON feature 0: its 'HEIGHT' of 'tall' is not"):
        city_from_geojson(_each({"HEIGHT": "tall"}))


@pytest.mark.parametrize("blank", ["", "   ", "\t", None, "NULL", "N/A", "unknown", " - ", "none"])
def test_a_blank_height_is_missing_as_null_is(blank) -> None:
    # "" and "NULL" failed the import ("its 'height' of '' is not a number"), where null was
    # missing
    props = ({"height": blank}, {"height": blank, "building:levels": 4}, {"height": 15})
    with pytest.raises(GatetraceError, match=r"^1 of 3 GeoJSON buildings have no height"):
        city_from_geojson(_each(*props))
    city = city_from_geojson(_each(*props), default_height_m=9.0)
    assert _heights(city) == [9.0, 12.0, 15.0]
    # a blank height falls through to the next height property, as a null one does
    assert _heights(city_from_geojson(_each({"height": blank, "building:height": 7}))) == [7.0]


def test_a_height_of_0_or_less_is_unknown_and_noted() -> None:
    # Microsoft's building footprints write -1 for unknown: the import failed on feature 0
    # ("a non-positive height") and no default height could help
    props = (
        {"height": -1},
        {"height": 0, "building:levels": 3},
        {"height": "-1 m"},
        {"height": 15},
    )
    with pytest.raises(GatetraceError) as err:
        city_from_geojson(_each(*props))
    assert str(err.value).startswith(
        "2 of 4 GeoJSON buildings have no height (properties height, building:height, height_m, "
        "est_height, heightroof, height_roof, bldg_height, roof_height, building:levels, levels, "
        "num_floors) (3 have a height of 0 or less, read as "
        "unknown); "
    )
    city = city_from_geojson(_each(*props), default_height_m=8.0)
    assert _heights(city) == [8.0, 9.0, 8.0, 15.0]
    assert city.notes[0] == (
        "3 GeoJSON buildings have a height of 0 or less (Microsoft's building footprints write -1 "
        "for unknown, a shapefile's empty number field reads 0), read as unknown as a missing "
        "height is: their next height property, else levels (× 3 m), else the default height "
        "stand instead"
    )
    # the next height property comes first, as for a missing one
    assert _heights(city_from_geojson(_each({"height": -1, "est_height": 6.5}))) == [6.5]
    assert not any("0 or less" in n for n in city_from_geojson(_each({"height": 4})).notes)


def test_overture_maps_floors_are_levels_and_its_underground_buildings_are_skipped() -> None:
    # an Overture buildings export (overturemaps download --type=building -f geojson): its
    # num_floors was not read, and a building marked is_underground stood as a solid block
    props = (
        {"height": 21.34, "num_floors": 4, "min_height": 3.0, "is_underground": False},
        {"num_floors": 5, "is_underground": None},
        {"height": 6.0, "is_underground": True},
        {"height": None, "num_floors": None},
        {"height": 9.0, "is_underground": "true"},
    )
    city = city_from_geojson(_each(*props), default_height_m=7.0)
    assert _heights(city) == [21.34, 15.0, 7.0]  # (metres, as Overture's heights are)
    assert (
        "2 GeoJSON buildings underground (Overture Maps' is_underground=true, OpenStreetMap's "
        "location=underground) were skipped: no obstacle above the ground"
    ) in city.notes
    with pytest.raises(GatetraceError, match=r"or location=underground: skipped\)$"):
        city_from_geojson(_each({"height": 6.0, "is_underground": True}))


def test_an_openstreetmap_building_located_underground_is_skipped() -> None:
    # building=yes + location=underground (an underground car park) stood as a solid block
    site = _each({"building": "yes", "height": 5, "location": "underground"},
                 {"building": "yes", "height": 12, "location": "roof"},
                 {"building": "yes", "height": 9})  # fmt: skip
    city = city_from_geojson(site)
    assert _heights(city) == [12.0, 9.0]
    assert city.notes[0].startswith("1 GeoJSON building underground (Overture Maps' ")


def test_the_building_count_of_pieces_is_noted_with_the_features_it_comes_from() -> None:
    # city show and city info count footprint pieces: a MultiPolygon of 3 read as 3 buildings,
    # a footprint split by the square's edge as 2, without a word of the features' count
    multi = _each({"height": 10}, {"height": 12})
    multi["features"][0]["geometry"] = {
        "type": "MultiPolygon",
        "coordinates": [[_box(0, 0, 20, 20)], [_box(30, 0, 40, 20)], [_box(0, 30, 20, 40)]],
    }
    city = city_from_geojson(multi)
    assert len(city.buildings) == 4
    assert (
        "the city's 4 buildings are the footprint pieces of 2 GeoJSON features (each polygon of "
        "a MultiPolygon, and each piece that the square's edge or 3-D parts split a footprint "
        "into, counts as one)"
    ) in city.notes
    # a U whose arms the 300 m square's edge cuts apart: 2 pieces of 1 feature, and a box
    u = [[0, 0], [100, 0], [100, 100], [80, 100], [80, 20], [20, 20], [20, 100], [0, 100], [0, 0]]
    site = _each({"height": 10}, {"height": 10}, {"height": 10})
    site["features"][2]["geometry"]["coordinates"] = [_box(40, 150, 60, 170)]
    site["features"][0]["geometry"]["coordinates"] = [[[x, 390 - y] for x, y in u]]
    site["features"][1]["geometry"]["coordinates"] = [_box(0, 0, 20, 20)]  # (square: y 45–345)
    cut = city_from_geojson(site, size_m=300.0)
    assert len(cut.buildings) == 3
    assert any(
        n.startswith("the city's 3 buildings are the footprint pieces of 2 ") for n in cut.notes
    )
    # one piece a feature: no note
    assert not any("footprint pieces" in n for n in city_from_geojson(_each({"height": 5})).notes)


@settings(max_examples=40, deadline=None)
@given(
    st.sampled_from(
        [
            "height",
            "building:height",
            "height_m",
            "est_height",
            "building:levels",
            "levels",
            "num_floors",
            "building",
        ]
    ),
    st.lists(st.booleans(), min_size=16, max_size=16),
)
def test_any_casing_of_a_property_name_reads_as_the_lower_case_one(key, upper) -> None:
    spelt = "".join(c.upper() if u else c for c, u in zip(key, upper, strict=False))
    value = "yes" if key == "building" else 4
    lower = city_from_geojson(_each({key: value}, {"height": 7}), default_height_m=2.0)
    other = city_from_geojson(_each({spelt: value}, {"height": 7}), default_height_m=2.0)
    levels = key in ("building:levels", "levels", "num_floors")
    # (a building tag: the untagged 7 m one is skipped and the default height stands)
    expected = [2.0] if key == "building" else [12.0 if levels else 4.0, 7.0]
    assert _heights(other) == _heights(lower) == expected
    assert other.notes == lower.notes


def test_new_york_citys_heightroof_is_read_in_feet_and_noted() -> None:
    # NYC Open Data's building footprints: heightroof (height_roof in newer releases) in feet,
    # and groundelev; none was read, so every building lacked a height
    site = _each({"heightroof": "100", "groundelev": "30"}, {"HEIGHTROOF": 50.0, "GROUNDELEV": 12},
                 {"height_roof": 20}, {"heightroof": "12 m"})  # fmt: skip
    for unit in ("m", "ft"):  # (its unit is NYC's, whatever --height-unit says)
        city = city_from_geojson(site, height_unit=unit)
        assert _heights(city) == pytest.approx([30.48, 15.24, 6.096, 12.0])
    notes = city_from_geojson(site).notes
    assert (
        "2 GeoJSON buildings took their height from 'heightroof', read in feet as New York City's "
        "building footprints document it, not in the height unit 'm' (--height-unit applies to "
        "the other height properties)"
    ) in notes
    assert any(n.startswith("1 GeoJSON building took its height from 'height_roof'") for n in notes)
    assert (
        "2 GeoJSON buildings give a ground elevation ('groundelev' or 'ground_elevation', New York "
        "City's, in feet above sea level: 12 to 30 ft), which is not read: the city's ground is "
        "flat at z = 0, and each height stands from it"
    ) in notes
    assert not any("took" in n for n in city_from_geojson(site, height_unit="ft").notes)


def test_height_m_is_metres_and_bldg_and_roof_height_follow_the_height_unit() -> None:
    site = _each({"height_m": 10}, {"BLDG_HEIGHT": 20}, {"ROOF_HEIGHT": "30"})
    assert _heights(city_from_geojson(site)) == [10.0, 20.0, 30.0]
    feet = city_from_geojson(site, height_unit="ft")
    assert _heights(feet) == pytest.approx([10.0, 20 * 0.3048, 30 * 0.3048])
    assert any(n.startswith("1 GeoJSON building took its height from 'height_m', read in "
                            "metres as its name says, not in the height unit 'ft'")
               for n in feet.notes)  # fmt: skip


@pytest.mark.parametrize(
    ("props", "expected"),
    [
        # the order of the height keys: the first one with a height stands
        ({"height": 5, "heightroof": 100, "bldg_height": 7}, 5.0),
        ({"est_height": 6, "heightroof": 100}, 6.0),
        ({"heightroof": 100, "height_roof": 50, "bldg_height": 7}, 30.48),
        ({"height_roof": 50, "bldg_height": 7, "roof_height": 8}, 15.24),
        ({"bldg_height": 7, "roof_height": 8}, 7.0),
        ({"heightroof": -1, "bldg_height": 7}, 7.0),  # (0 or less: unknown, the next stands)
        ({"roof_height": 8, "building:levels": 4}, 8.0),
    ],
)
def test_the_height_keys_take_precedence_in_their_documented_order(props, expected) -> None:
    assert _heights(city_from_geojson(_each(props))) == [pytest.approx(expected)]


_OVERTURE_SOURCES = [{"property": "", "dataset": "OpenStreetMap", "record_id": "w1@3"}]


def _overture(ring: list[list[float]], **props) -> dict:
    """An Overture Maps buildings-theme feature (its sources list, no building tag)."""
    return {"type": "Feature", "properties": {"sources": _OVERTURE_SOURCES, **props},
            "geometry": {"type": "Polygon", "coordinates": [ring]}}  # fmt: skip


def _local(*features: dict) -> dict:
    crs = {"type": "name", "properties": {"name": "local"}}
    return {"type": "FeatureCollection", "crs": crs, "features": list(features)}


def test_overture_heights_are_metres_whatever_the_height_unit_says() -> None:
    # --height-unit ft read Overture's metres as feet (a 30 m building 9.1 m tall)
    site = _local(_overture(_box(0, 0, 20, 20), height=30.0, roof_height=4.0),
                  _overture(_box(60, 0, 80, 20), roof_height=4.0, num_floors=2),
                  _overture(_box(120, 0, 140, 20), theme="buildings", type="building",
                            sources=None, height="12"))  # fmt: skip
    for unit in ("m", "ft"):
        # (its roof_height is the roof's own height, not the building's)
        assert _heights(city_from_geojson(site, height_unit=unit)) == [30.0, 6.0, 12.0]
    feet = city_from_geojson(site, height_unit="ft")
    assert (
        "2 GeoJSON buildings took their height from Overture Maps' 'height', read in metres as "
        "Overture Maps' schema gives it, not in the height unit 'ft' (--height-unit applies to "
        "the other height properties)"
    ) in feet.notes
    assert not any("Overture" in n for n in city_from_geojson(site).notes)
    # a file of another source still reads its bare numbers in the height unit
    plain = _each({"height": 30.0, "roof_height": 4.0})
    assert _heights(city_from_geojson(plain, height_unit="ft")) == [pytest.approx(9.144)]


def test_overture_building_parts_replace_their_building_as_3d_parts() -> None:
    # they were buildings of their own: 4 buildings of a building and its 2 parts (and one
    # more), and the outline with the tower's 200 m stood over the whole 20 m podium
    plain = {"type": "Feature", "properties": {"height": 5.0},  # (not Overture's: untagged)
             "geometry": {"type": "Polygon", "coordinates": [_box(100, 0, 110, 10)]}}  # fmt: skip
    tower = {"type": "building_part", "building_id": "b1", "height": 200.0}
    site = _local(
        _overture(_box(0, 0, 60, 60), id="b1", has_parts=True, height=200.0),
        _overture(_box(0, 0, 60, 60), id="p1", building_id="b1", height=20.0),
        _overture(_box(20, 20, 40, 40), id="p2", **tower),
        _overture(_box(200, 0, 230, 30), id="b2", height=30.0),
        plain,
    )
    city = city_from_geojson(site, size_m=300.0)
    assert sorted((round(b.footprint.area), b.height_m) for b in city.buildings) == [
        (400, 200.0), (900, 30.0), (3600, 20.0),
    ]  # fmt: skip
    assert (
        "2 GeoJSON building:part features (3-D parts) replaced the building outlines where they "
        "cover them, each part solid from the ground up to its height (1 outline covered whole); "
        "2 of them are Overture Maps' building_part features, read as 3-D parts"
    ) in city.notes
    assert any(
        n.startswith("1 GeoJSON polygon without a building tag was skipped") for n in city.notes
    )
    # GDAL's text of the sources list marks Overture's features too
    text = json.dumps(_OVERTURE_SOURCES)
    outline = _overture(_box(0, 0, 20, 20), sources=text, height=10.0)
    gdal = _local(outline, _overture(_box(0, 0, 20, 20), sources=text, building_id="x", height=6.0))
    assert _heights(city_from_geojson(gdal)) == [6.0]


def test_a_piece_above_the_ground_is_noted_with_the_ground_it_closes() -> None:
    # a skyway between two buildings (min_height 10 m) stood from the ground without a word,
    # closing the street under it; a tower part on its podium closes nothing
    site = _local(
        _feature(_box(0, 0, 40, 40)),
        _feature(_box(60, 0, 100, 40)),
        {"type": "Feature", "properties": {"height": 20, "min_height": "10 m"},
         "geometry": {"type": "Polygon", "coordinates": [_box(40, 15, 60, 25)]}},
        {"type": "Feature", "properties": {"height": 30, "building:min_level": 2},
         "geometry": {"type": "Polygon", "coordinates": [_box(0, 60, 10, 70)]}},
        {"type": "Feature", "properties": {"height": 50, "min_height": 20},  # (on feature 0)
         "geometry": {"type": "Polygon", "coordinates": [_box(10, 10, 30, 30)]}},
        {"type": "Feature", "properties": {"height": 9, "min_height": 0, "min_floor": "x"},
         "geometry": {"type": "Polygon", "coordinates": [_box(0, 200, 10, 210)]}},
    )  # fmt: skip
    city = city_from_geojson(site, size_m=300.0)
    assert len(city.buildings) == 6  # (each stands, solid from the ground)
    assert (
        "2 GeoJSON buildings or parts (features 2, 3) start above the ground (min_height, "
        "building:min_level or min_floor above 0, or NYC's feat_code of a sky bridge or "
        "cantilevered building: a skyway, a bridge between buildings, an overhang), but the "
        "height map has no overhangs: each stands solid from the ground up to its height, "
        "closing 300 m² of ground under them where nothing else stands (a street under a skyway "
        "is closed to flight; leave such features out of the file where the way under them "
        "matters)"
    ) in city.notes
    on_podium = _local(_feature(_box(0, 0, 40, 40)), site["features"][4])
    assert not any("above the ground" in n for n in city_from_geojson(on_podium).notes)


def _lonlat_site(stray: dict | None = None) -> dict:
    ring = lambda x, y: _box(x, y, x + 0.0002, y + 0.0002)  # noqa: E731
    features = [_feature(ring(-73.98 + 0.001 * i, 40.75)) for i in range(4)]
    if stray is not None:
        features.insert(2, stray)
    return {"type": "FeatureCollection", "features": features}


def test_a_stray_feature_at_null_island_is_named_by_the_error() -> None:
    # a footprint at (0, 0), a common export fault, failed the file as a span too large,
    # naming no feature
    stray = {**_feature(_box(0, 0, 0.0001, 0.0001)), "id": "way/123"}
    with pytest.raises(GatetraceError) as err:
        city_from_geojson(_lonlat_site(stray))
    assert str(err.value) == (
        "the GeoJSON's longitude / latitude coordinates span 74° (over 8,212 km), far more than "
        "a city block: feature 2 (id 'way/123') at lon 0.00005, lat 0.00005 lies far from the "
        "other features, which span 0.0032° around lon -73.97840, lat 40.75010: a stray feature "
        "(one at 0, 0, 'null island', is a common export fault); remove it from the file"
    )
    with pytest.raises(GatetraceError, match=r"\(CRS 'EPSG:4326'\) span 74° .*: feature 2 "):
        city_from_geojson(_lonlat_site(stray), crs="EPSG:4326")
    assert len(city_from_geojson(_lonlat_site()).buildings) == 4
    # a site spread wide is no stray's: the error as before
    wide = _lonlat_site()
    wide["features"] = [_feature(_box(x, 41.0, x + 0.1, 41.1)) for x in range(-74, -69)]
    with pytest.raises(GatetraceError, match=r"they would be read as longitude / latitude"):
        city_from_geojson(wide)


def test_a_stray_feature_in_metres_is_named_by_the_fit() -> None:
    # UTM metres without a CRS and a footprint at (0, 0): the square, centred on the box of
    # both, held no building, and the error named no feature
    site = {"type": "FeatureCollection", "features": [
        _feature(_box(583000 + 60 * i, 4507000, 583020 + 60 * i, 4507020)) for i in range(4)
    ]}  # fmt: skip
    site["features"].append({**_feature(_box(0, 0, 10, 10)), "properties": {"height": 5, "@id": 7}})
    for fit in ("clip", "scale"):
        with pytest.raises(GatetraceError) as err:
            city_from_geojson(site, fit=fit)
        assert str(err.value).endswith(
            f"({fit}), as the footprints span 583,200 × 4,507,020 m: feature 4 (id 7) at x 5, "
            "y 5 lies far from the other features, which span 200 m around x 583,100, y "
            "4,507,010: a stray feature (one at 0, 0, 'null island', is a common export fault); "
            "remove it from the file"
        )


_RING = _box(0, 0, 20, 20)


@pytest.mark.parametrize(
    ("geometry", "match"),
    [
        # (each failed with Python's words: TypeError("'int' object is not iterable"), …)
        ({"type": "Polygon", "coordinates": _RING},
         r"^GeoJSON feature 0's Polygon coordinates are a list of rings, each a list of \[x, y\] "
         r"positions, but ring 0 holds a number \(item 0\), not \[x, y\] positions, one level "
         r"too shallow$"),
        ({"type": "Polygon", "coordinates": [[_RING]]},
         r"but ring 0 holds lists of positions \(item 0\), one level too deep$"),
        ({"type": "MultiPolygon", "coordinates": [_RING]},
         r"^GeoJSON feature 0's MultiPolygon coordinates are a list of polygons, each a list of "
         r"rings of \[x, y\] positions, but polygon 0's ring 0 holds a number \(item 0\)"),
        ({"type": "Polygon", "coordinates": [[[0], *_RING[1:]]]},
         r"but ring 0 holds a position of 1 number \(item 0\), not \[x, y\]$"),
        ({"type": "MultiPolygon", "coordinates": [[_RING], 5]},
         r"but polygon 1 is a number, not a list of rings$"),
    ],
)  # fmt: skip
def test_coordinates_nested_wrongly_are_one_clear_error(geometry, match) -> None:
    site = _local({"type": "Feature", "properties": {"height": 10}, "geometry": geometry})
    with pytest.raises(GatetraceError, match=match):
        city_from_geojson(site)


def test_a_positions_altitude_and_further_numbers_are_left_out() -> None:
    # GeoJSON's positions may hold more than x, y: 4 numbers, or a ring mixing 2 and 3, failed
    four = [[x, y, 5.0, 1.0] for x, y in _RING]
    mixed = [[*p, 3.0] if i % 2 else p for i, p in enumerate(_box(40, 0, 60, 20))]
    site = _local(_feature(four), _feature(mixed))
    assert [b.footprint.area for b in city_from_geojson(site).buildings] == [400.0, 400.0]


def test_feet_and_inches_as_openstreetmap_writes_them_are_read() -> None:
    # OpenStreetMap's wiki gives height=12'6" for feet and inches: "not a number" failed it
    site = _each({"height": "12'6\""}, {"height": " 7' 4\" "}, {"min_height": "1'0\"", "height": 9})
    assert _heights(city_from_geojson(site)) == pytest.approx(
        [12.5 * 0.3048, (7 + 4 / 12) * 0.3048, 9.0]
    )
    with pytest.raises(GatetraceError, match=r"its 'height' of \"12'6\" is not a number"):
        city_from_geojson(_each({"height": "12'6"}))  # (no inch mark: not read as either)


@pytest.mark.parametrize(
    ("head", "match"),
    [
        (b"\x1f\x8b\x08\x00", r"is not GeoJSON text but gzip-compressed data: decompress it"),
        (b"PK\x03\x04\x14\x00", r"is not GeoJSON text but a zip archive \(a zipped shapefile"),
        (b"\x00\x00\x27\x0a\x00\x00", r"is not GeoJSON text but an Esri shapefile: convert it"),
        (b"SQLite format 3\x00\x10", r"is not GeoJSON text but a GeoPackage or SQLite database"),
        (b"PAR1\x15\x04", r"is not GeoJSON text but a Parquet file \(Overture Maps' GeoParquet"),
    ],
)
def test_a_binary_file_of_footprints_is_named(tmp_path, head: bytes, match: str) -> None:
    # each read "not valid JSON ('utf-8' codec can't decode byte 0x8b …)"
    path = tmp_path / "site.geojson"
    path.write_bytes(head + bytes(range(256)))
    with pytest.raises(GatetraceError, match=match):
        load_geojson(path)
    path.write_bytes(b"\xff\xfe{}")  # (none of them: as before)
    with pytest.raises(GatetraceError, match=r"is not valid JSON \('utf-8' codec"):
        load_geojson(path)


def test_the_fits_drop_note_names_a_stray_feature() -> None:
    # the square, centred on the box of the site and its stray, cut the site: the note said
    # only how many were dropped
    site = _local(*[_feature(_box(100 * i, 0, 100 * i + 20, 20)) for i in range(9)],
                  {**_feature(_box(1500, 0, 1510, 10)), "id": "w9"})  # fmt: skip
    note = next(n for n in city_from_geojson(site).notes if " dropped " in n)
    assert note.endswith(
        "times its size); feature 9 (id 'w9') at x 1,505, y 5 lies far from the other features, "
        "which span 820 m around x 410, y 10: a stray feature (one at 0, 0, 'null island', is a "
        "common export fault); remove it from the file"
    )
    wide = _local(*[_feature(_box(300 * i, 0, 300 * i + 20, 20)) for i in range(6)])
    note = next(n for n in city_from_geojson(wide).notes if " dropped " in n)
    assert note.endswith("times its size)")  # (a site larger than the square: no stray)


@settings(max_examples=25, deadline=None)
@given(
    st.integers(2, 8),
    st.integers(0, 8),
    st.floats(-170.0, 170.0),
    st.floats(-80.0, 80.0),
    st.floats(1.0, 100.0),
)
def test_one_stray_among_lonlat_footprints_is_the_one_named(n, where, lon, lat, off) -> None:
    # wherever the site lies, a footprint more than 0.5° from it is the one the error names
    site = _lonlat_site()
    site["features"] = [
        _feature(_box(lon + 0.001 * i, lat, lon + 0.001 * i + 0.0002, lat + 0.0002))
        for i in range(n)
    ]
    x = max(-179.9, min(179.9, lon + off if lon < 0 else lon - off))
    site["features"].insert(min(where, n), _feature(_box(x, 0.0, x + 0.0001, 0.0001)))
    with pytest.raises(GatetraceError) as err:
        city_from_geojson(site)
    assert f": feature {min(where, n)} at lon " in str(err.value)
    assert str(err.value).endswith("remove it from the file")


def test_an_overture_building_whose_parts_the_file_lacks_is_noted() -> None:
    # overturemaps download --type=building alone: a building with parts stands at its
    # tallest part's height over its whole footprint, without a word
    lone = _overture(_box(0, 0, 60, 60), id="b1", has_parts=True, height=200.0)
    city = city_from_geojson(_local(lone, _overture(_box(100, 0, 120, 20), height=9.0)))
    assert (
        "1 Overture Maps building has 3-D parts (has_parts) that the file does not hold: it "
        "stands at its own height (its tallest part's, as Overture gives it) over its whole "
        "footprint; download its parts too (overturemaps download --type=building_part) and "
        "give them in the same file, to be read as 3-D parts"
    ) in city.notes
    part = _overture(_box(0, 0, 60, 60), id="p1", building_id="b1", height=20.0)
    joined = city_from_geojson(_local(lone, part))
    assert not any("has_parts" in n for n in joined.notes)
    assert _heights(joined) == [20.0]


def test_roof_height_beside_a_roof_description_is_the_roofs_own() -> None:
    # an OpenStreetMap export written to a shapefile has roof:height as roof_height, the
    # roof's own height: it stood as the building's
    site = _each({"roof_height": 3, "roof_shape": "gabled", "building:levels": 4},
                 {"ROOF_HEIGHT": 3, "ROOF:LEVELS": 1}, {"roof_height": 25})  # fmt: skip
    with pytest.raises(GatetraceError, match=r"^1 of 3 GeoJSON buildings have no height"):
        city_from_geojson(site)
    assert _heights(city_from_geojson(site, default_height_m=8.0)) == [12.0, 8.0, 25.0]


def test_new_york_citys_sky_bridges_are_noted_as_raised() -> None:
    # NYC's footprints map a sky bridge (feature code 2110) as a building from the ground
    site = _each({"heightroof": 100, "feat_code": "2100"}, {"heightroof": 60, "feat_code": 2110},
                 {"height": 9, "feat_code": 2110})  # (not NYC's: no heightroof)  # fmt: skip
    note = next(n for n in city_from_geojson(site).notes if "above the ground" in n)
    assert note.startswith("1 GeoJSON building or part (feature 1) starts above the ground")


def test_a_crs_given_over_the_files_crs_member_is_noted() -> None:
    # --crs over a file whose crs member names another CRS: the member was ignored silently
    site = _each({"height": 10}, {"height": 12})  # (its member: local)
    utm = {"type": "name", "properties": {"name": "urn:ogc:def:crs:EPSG::32618"}}
    note = (
        "the GeoJSON's coordinates were read in the CRS 'local' given (--crs or geojson_crs), "
        "not in the CRS 'urn:ogc:def:crs:EPSG::32618' that the file's legacy crs member names"
    )
    assert note in city_from_geojson({**site, "crs": utm}, crs="local").notes
    same = city_from_geojson({**site, "crs": utm}, crs="EPSG:32618", size_m=1000.0)
    assert not any("legacy crs member names" in n for n in same.notes)  # (the same CRS)
    assert not any("legacy crs member" in n for n in city_from_geojson(site, crs="LOCAL").notes)


def _rectangles(n: int, lonlat: bool, seed: int) -> dict:
    """``n`` rectangles (every other one turned) over about 900 m, in lon/lat or metres."""
    rng = np.random.default_rng(seed)
    feats = []
    for k in range(n):
        x, y = rng.uniform(-50.0, 950.0, 2)
        w, d = rng.uniform(3.0, 40.0, 2)
        ring = shapely.affinity.rotate(shapely.box(x, y, x + w, y + d), 17.0 * (k % 2))
        xy = np.asarray(ring.exterior.coords)
        if lonlat:
            xy = xy / (111_320.0 * np.array([0.76, 1.0])) + (-73.99, 40.75)
        feats.append({
            "type": "Feature",
            "properties": {"height": float(rng.uniform(5.0, 100.0))},
            "geometry": {"type": "Polygon", "coordinates": [xy.round(7).tolist()]},
        })  # fmt: skip
    return {"type": "FeatureCollection", "features": feats}


def test_the_fit_and_projection_are_one_call_over_all_footprints(monkeypatch) -> None:
    # (one shapely.transform, set_precision and intersection per footprint were most of a
    # 5,000-building site's import: benchmarks/city_import.py)
    data, calls, transform = _rectangles(40, True, 0), [], shapely.transform
    monkeypatch.setattr(shapely, "transform", lambda *a, **k: calls.append(1) or transform(*a, **k))
    city = city_from_geojson(data)
    assert len(city.buildings) >= 30
    assert len(calls) == 2  # (the projection's and the fit's)


@settings(max_examples=8, deadline=None)
@given(
    st.integers(1, 25), st.booleans(), st.sampled_from(["clip", "scale"]),
    st.sampled_from([914.4, 400.0]), st.integers(0, 2**16),
)  # fmt: skip
def test_the_fit_over_all_footprints_is_the_fit_of_each(n, lonlat, fit, size, seed) -> None:
    # the footprints projected, moved, snapped and clipped together are those of each on its
    # own, bit for bit, each with its own height (the reference makes every shapely call on
    # one footprint at a time: a batched call that mixed footprints up fails it)
    from gatetrace.city.geojson import _project

    data = _rectangles(n, lonlat, seed)
    try:
        city = city_from_geojson(data, fit=fit, size_m=size)
    except GatetraceError as exc:  # (all outside the square: no city to compare)
        assert "no GeoJSON building lies inside" in str(exc)
        return
    polys = [
        (shapely.geometry.shape(f["geometry"]), f["properties"]["height"]) for f in data["features"]
    ]
    transform, projected = shapely.transform, []

    def each(geometries, fn, **kw):  # (the projection's one call over all, made per footprint)
        projected.extend(transform(g, fn, **kw) for g in geometries)
        out = np.empty(len(geometries), dtype=object)
        out[:] = projected[-len(geometries) :]
        return out

    if lonlat:  # (_project's PROJ transformer, on each footprint alone, paired here)
        with mock.patch.object(shapely, "transform", each):
            _project(polys, None)
        assert len(projected) == n  # (one call over all n, made one footprint at a time)
        polys = [(p, h) for p, (_, h) in zip(projected, polys, strict=True)]
    moved = [p for p, _ in polys]
    x0, y0, x1, y1 = shapely.total_bounds(shapely.GeometryCollection(moved))
    s = size / max(x1 - x0, y1 - y0) if fit == "scale" else 1.0
    square = shapely.box(0.0, 0.0, size, size)
    expected = []
    for p, h in polys:
        q = shapely.affinity.affine_transform(
            p, [s, 0, 0, s, size / 2 - s * (x0 + x1) / 2, size / 2 - s * (y0 + y1) / 2]
        )
        q = shapely.set_precision(q, 0.01).intersection(square)
        expected += [(g.wkb, h) for g in shapely.get_parts(q) if isinstance(g, shapely.Polygon)
                     and g.area >= 1.0]  # fmt: skip
    assert [(b.footprint.wkb, b.height_m) for b in city.buildings] == expected
