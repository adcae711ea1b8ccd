"""Malformed input thrown at every reader of it: a config or settings mapping mutated (a key
dropped or added, a value of another JSON type, one nested in a list), a file of each kind with
bytes changed or cut off, or a valid container of the wrong contents. Each reader either reads it
or raises one :class:`GatetraceError`; any other exception (or a crash) is a defect."""

from __future__ import annotations

import copy
import functools
import json
import math
import re
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from gatetrace.errors import GatetraceError

FUZZ = settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)

#: Values of every JSON type (and the floats and integers JSON can carry that no field takes).
ODD_VALUES = st.sampled_from(
    [None, True, False, "", "x", [], [1], [None], [[1, 2]], {}, {"a": 1}, 0, -1, 1.5, -0.0,
     math.nan, math.inf, -math.inf, 2**63, -(10**30), 1e308]
)  # fmt: skip
OPS = ("replace", "drop", "add", "wrap")


def _paths(obj: Any, prefix: tuple = ()) -> Iterator[tuple]:
    """The path of every value nested in ``obj`` (``()``: the whole)."""
    yield prefix
    if isinstance(obj, dict | list):
        for k, v in obj.items() if isinstance(obj, dict) else enumerate(obj):
            yield from _paths(v, (*prefix, k))


def _mutate(obj: Any, path: tuple, op: str, value: Any) -> Any:
    """A copy of ``obj`` with the value at ``path`` replaced by ``value``, dropped, nested in a
    list, or (``add``) an unknown key of ``value`` beside it."""
    if not path:
        return value if op == "replace" else obj
    obj = copy.deepcopy(obj)
    parent = obj
    for p in path[:-1]:
        parent = parent[p]
    last = path[-1]
    if op == "replace":
        parent[last] = value
    elif op == "drop":
        del parent[last]
    elif op == "add" and isinstance(parent, dict):
        parent["no_such_key"] = value
    elif op == "wrap":
        parent[last] = [parent[last]]
    return obj


def mutations(base: Any) -> st.SearchStrategy[list[tuple[tuple, str, Any]]]:
    """One to three edits ``(path, op, value)`` of the valid ``base``."""
    edit = st.tuples(st.sampled_from(list(_paths(base))), st.sampled_from(OPS), ODD_VALUES)
    return st.lists(edit, min_size=1, max_size=3)


def mutated(base: Any, edits: list[tuple[tuple, str, Any]]) -> Any:
    out = base
    for path, op, value in edits:
        try:
            out = _mutate(out, path, op, value)
        except (KeyError, IndexError, TypeError):  # (an earlier edit removed the path)
            pass
    return out


def reads_or_refuses(read: Callable[[Any], Any], data: Any) -> None:
    """``read(data)`` succeeds or raises GatetraceError; any other exception propagates."""
    try:
        read(data)
    except GatetraceError as exc:
        assert str(exc) and "\n" not in str(exc)


def _json(d: Any) -> Any:
    return json.loads(json.dumps(d))


# --- configs and settings -------------------------------------------------------------------


def _env_base() -> dict:
    from gatetrace.env.config import env_preset

    return _json(env_preset("small").to_dict())


def _run_base() -> dict:
    from gatetrace.policy import policy_preset
    from gatetrace.train.config import RunConfig, TrainConfig, ppo_preset

    config = RunConfig(policy_preset("cpu"), ppo_preset("cpu"), TrainConfig(), {"city": "small"})
    return _json(config.to_dict())


def _meta_base() -> dict:
    from gatetrace.groups import URBAN_DRONE_GROUPS
    from gatetrace.trace.schema import TraceMeta

    meta = TraceMeta(URBAN_DRONE_GROUPS, 2, 0.5, ("goal", "coverage"), seed=3,
                     config={"rollout": {"trajectories": 2}}, action_start=(0, -1, 0))  # fmt: skip
    return _json(meta.to_dict())


@FUZZ
@given(edits=mutations(_env_base()))
def test_env_config_from_dict_reads_or_refuses(edits) -> None:
    from gatetrace.env.config import EnvConfig

    reads_or_refuses(EnvConfig.from_dict, mutated(_env_base(), edits))


@FUZZ
@given(edits=mutations(_run_base()))
def test_run_config_from_dict_reads_or_refuses(edits) -> None:
    # (its policy, ppo and train sections: PolicyConfig, PPOConfig and TrainConfig.from_dict)
    from gatetrace.train.config import RunConfig

    reads_or_refuses(RunConfig.from_dict, mutated(_run_base(), edits))


@FUZZ
@given(edits=mutations(_meta_base()))
@example(edits=[((), "replace", None)])  # (a TypeError: "argument of type 'NoneType' …")
def test_trace_meta_from_dict_reads_or_refuses(edits) -> None:
    from gatetrace.trace.schema import TraceMeta

    reads_or_refuses(TraceMeta.from_dict, mutated(_meta_base(), edits))


@FUZZ
@given(edits=mutations(_json({"goal": [0, 3], "wind": [3, 9], "clearance": [9, 14]})))
def test_group_spec_from_dict_reads_or_refuses(edits) -> None:
    from gatetrace.groups import GroupSpec

    base = {"goal": [0, 3], "wind": [3, 9], "clearance": [9, 14]}
    reads_or_refuses(GroupSpec.from_dict, mutated(base, edits))


def _rollout_base() -> dict:
    from gatetrace.trace.faults import parse_fault
    from gatetrace.trace.rollout import RolloutConfig

    faults = (parse_fault("wind:noisy@2-5,std=0.5"), parse_fault("goal+wind:offset@1,bias=0.2"))
    return _json(RolloutConfig(trajectories=3, faults=faults).to_dict())


@FUZZ
@given(edits=mutations(_rollout_base()))
def test_rollout_settings_and_faults_read_or_refuse(edits) -> None:
    # (as a trace file's config.rollout holds them; a key that is no field is the caller's)
    from gatetrace.trace.rollout import RolloutConfig

    data = mutated(_rollout_base(), edits)

    def read(d: Any) -> None:
        if isinstance(d, dict):
            RolloutConfig(**{k: v for k, v in d.items() if k != "no_such_key"})

    reads_or_refuses(read, data)


@FUZZ
@given(
    item=st.one_of(
        st.text(max_size=30),
        st.tuples(
            st.sampled_from(["time_limit_s", "wind_schedule", "city", "hold_steps", "x", ""]),
            st.sampled_from(["=", ":", "==", " = "]),
            st.one_of(st.text(max_size=12), ODD_VALUES.map(json.dumps)),
        ).map("".join),
    )
)
def test_env_set_items_read_or_refuse(item: str) -> None:
    # --env-set FIELD=JSON, parsed and given to the preset as the train command does
    from gatetrace.commands.train import assignments
    from gatetrace.env.config import env_preset

    reads_or_refuses(lambda s: env_preset("small", **assignments("--env-set", [s])), item)


@FUZZ
@given(spec=st.text(alphabet="goalwind+:stucknoisyoffsetdelayed@0123456789.-,=e ", max_size=40))
def test_fault_specs_read_or_refuse(spec: str) -> None:
    from gatetrace.trace.faults import parse_fault

    reads_or_refuses(parse_fault, spec)


# --- cities ---------------------------------------------------------------------------------


def _city_base() -> dict:
    from gatetrace.city import small_city

    return _json(small_city().to_dict())


@FUZZ
@given(edits=mutations(_city_base()))
@example(edits=[(("buildings", 3, "holes"), "replace", [[]])])  # (GEOS: a segmentation fault)
def test_city_file_reads_or_refuses(tmp_path: Path, edits) -> None:
    # the wind commands' --city-file reader (City.from_dict, then its keys checked)
    from gatetrace.commands.wind import _city

    city_file = tmp_path / "city.json"

    def read(d: Any) -> None:
        city_file.write_text(json.dumps(d), encoding="utf-8")
        _city("manhattan", 0, city_file, "m", "clip", None, None, False)

    reads_or_refuses(read, mutated(_city_base(), edits))


def test_a_city_with_an_empty_hole_is_refused_naming_it() -> None:
    # (shapely took the polygon with an empty interior ring as valid, and GEOS crashed the
    # process in the flight square's contains)
    from gatetrace.city.model import City

    data = _city_base()
    data["buildings"][3]["holes"] = [[]]
    with pytest.raises(GatetraceError, match=r"^building 3: a building footprint has an empty"):
        City.from_dict(data)


def _box(x: float, y: float, w: float = 40.0) -> list[list[float]]:
    return [[x, y], [x + w, y], [x + w, y + w], [x, y + w], [x, y]]


GEOJSON = {
    "type": "FeatureCollection",
    "crs": {"type": "name", "properties": {"name": "local"}},
    "features": [
        {"type": "Feature", "properties": {"height": 20, "building": "yes"},
         "geometry": {"type": "Polygon", "coordinates": [_box(300, 300), _box(310, 310, 10)]}},
        {"type": "Feature", "properties": {"building:levels": 3, "building": "yes"},
         "geometry": {"type": "MultiPolygon",
                      "coordinates": [[_box(500, 500)], [_box(600, 600)]]}},
        {"type": "Feature", "properties": {"height": "12 ft"},
         "geometry": {"type": "Polygon", "coordinates": [_box(100, 100)]}},
    ],
}  # fmt: skip


@FUZZ
@given(edits=mutations(GEOJSON))
@example(edits=[(("features", 0, "geometry", "coordinates", 0, 1, 0), "replace", 1e308)])
def test_geojson_reads_or_refuses(tmp_path: Path, edits) -> None:
    from gatetrace.city.geojson import load_geojson

    site = tmp_path / "site.geojson"

    def read(d: Any) -> None:
        site.write_text(json.dumps(d), encoding="utf-8")
        load_geojson(site)

    reads_or_refuses(read, mutated(GEOJSON, edits))


def test_a_geojson_coordinate_beyond_any_map_is_refused_naming_it(geojson_site) -> None:
    # (1e308 overflowed GEOS's fit to the square: a GEOSException "CGAlgorithmsDD::
    # orientationIndex encountered NaN/Inf numbers" from set_precision)
    from gatetrace.city.geojson import MAX_COORDINATE, load_geojson

    site = geojson_site([(300, 300, 340, 340, 20), (100, 100, 140, 140, 12)])
    data = json.loads(site.read_text(encoding="utf-8"))
    data["crs"] = {"type": "name", "properties": {"name": "local"}}
    load_geojson(site, crs="local")  # (as it is: read)
    far = MAX_COORDINATE * 10
    data["features"][1]["geometry"]["coordinates"][0][2][1] = far
    site.write_text(json.dumps(data), encoding="utf-8")
    said = f"GeoJSON feature 1 has a coordinate of {far:g}, beyond ±{MAX_COORDINATE:g}"
    with pytest.raises(GatetraceError, match=f"^{re.escape(said)}"):
        load_geojson(site)


# --- files ----------------------------------------------------------------------------------


_AT = st.floats(0.0, 1.0, exclude_max=True)
#: Damage to a file: cut at a fraction of its length, or bytes set at fractions of its length or
#: of its last 2 KiB (where a Parquet footer and a zip directory lie).
DAMAGE = st.one_of(
    st.tuples(st.just("cut"), _AT),
    st.tuples(st.sampled_from(["anywhere", "end"]),
              st.lists(st.tuples(_AT, st.integers(0, 255)), min_size=1, max_size=8)),
)  # fmt: skip


def _damaged(blob: bytes, damage: tuple[str, Any]) -> bytes:
    how, where = damage
    if how == "cut":
        return blob[: int(where * len(blob))]
    b = bytearray(blob)
    lo = max(len(b) - 2048, 0) if how == "end" else 0
    for at, byte in where:
        b[lo + int(at * (len(b) - lo))] = byte
    return bytes(b)


@functools.cache
def _file_bytes(kind: str) -> bytes:
    """A valid small file of ``kind`` (written once; its bytes are not in a failure's
    report, which hypothesis gives of the test's arguments)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp, "f")
        if kind == "trace":
            from gatetrace.trace.schema import write_traces
            from gatetrace.trace.synthetic import synthetic_traces

            write_traces(path, synthetic_traces(2, 20, seed=0))
        elif kind == "model":
            from gatetrace.policy import policy_preset
            from gatetrace.policy.network import GroupGatedPolicy
            from gatetrace.train.checkpoint import save_model

            save_model(path, GroupGatedPolicy(policy_preset("cpu").replace(lstm_hidden=16)))
        else:
            from gatetrace.train.demos import Demos, load_demos, save_demos

            a = _demos()
            demos = Demos(a["obs"], a["actions"], a["starts"], {}, a["rewards"], a["truncated"])
            path = save_demos(path.with_suffix(".npz"), demos)
            load_demos(path)
        return path.read_bytes()


@FUZZ
@given(damage=DAMAGE)
# (pyarrow's "Couldn't deserialize thrift: …\nDeserializing page header failed.\n" was a
# message of three lines)
@example(damage=("anywhere", [(0.035, 255)]))
def test_a_damaged_trace_file_is_refused(tmp_path: Path, damage) -> None:
    from gatetrace.trace.schema import read_traces, read_traces_sha256

    path = tmp_path / "t.parquet"
    path.write_bytes(_damaged(_file_bytes("trace"), damage))
    reads_or_refuses(read_traces, path)
    reads_or_refuses(read_traces_sha256, path)


@FUZZ
@given(damage=DAMAGE)
def test_a_damaged_model_file_is_refused(tmp_path: Path, damage) -> None:
    from gatetrace.train.checkpoint import load_policy

    path = tmp_path / "model.safetensors"
    path.write_bytes(_damaged(_file_bytes("model"), damage))
    reads_or_refuses(load_policy, path)


def _demos() -> dict[str, np.ndarray]:
    """The arrays of a valid demonstration file of 6 steps in two episodes, the first cut by a
    time limit."""
    meta = json.dumps({"format": "gatetrace-demos-v2", "env": {"city": "small"}})
    return {
        "obs": np.zeros((6, 4), np.float32),
        "actions": np.ones((6, 3), np.int64),
        "starts": np.array([1, 0, 0, 1, 0, 0], bool),
        "meta": np.array(meta),
        "rewards": np.zeros(6, np.float32),
        "truncated": np.array([0, 0, 1, 0, 0, 0], bool),
    }


@FUZZ
@given(damage=DAMAGE)
def test_a_damaged_demonstration_file_is_refused(tmp_path: Path, damage) -> None:
    from gatetrace.train.demos import load_demos

    path = tmp_path / "d.npz"
    path.write_bytes(_damaged(_file_bytes("demos"), damage))
    reads_or_refuses(load_demos, path)


ODD_ARRAYS = st.sampled_from([
    None,  # (the array left out)
    np.zeros((6, 0), np.int64), np.zeros((0, 3), np.int64), np.zeros((6, 3, 2), np.int64),
    np.zeros((6, 3), np.float64), np.full((6, 3), -2, np.int64),
    np.full((6, 4), np.nan, np.float32),
    np.zeros(6, np.int64), np.zeros(7, bool), np.zeros(6, "U3"), np.array(3), np.array("x"),
    np.array(json.dumps([1])), np.array(json.dumps({"format": ["v2"]})),
])  # fmt: skip


@FUZZ
@given(changes=st.dictionaries(st.sampled_from(sorted(_demos())), ODD_ARRAYS, max_size=3))
@example(changes={"actions": np.zeros((6, 0), np.int64)})  # (a ValueError of actions.min())
def test_a_demonstration_file_of_wrong_contents_is_refused(tmp_path: Path, changes) -> None:
    from gatetrace.train.demos import load_demos

    arrays = _demos()
    for name, value in changes.items():
        if value is None:
            del arrays[name]
        else:
            arrays[name] = value
    path = tmp_path / "d.npz"
    np.savez(path, **arrays)
    reads_or_refuses(load_demos, path)
