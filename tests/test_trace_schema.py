"""The Parquet trace schema: round trip, validation messages, atomic writes."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gatetrace.errors import GatetraceError
from gatetrace.groups import GroupSpec
from gatetrace.trace.schema import (
    META_KEY,
    SCHEMA_VERSION,
    TraceMeta,
    Traces,
    expected_columns,
    read_traces,
    write_traces,
)
from gatetrace.trace.synthetic import synthetic_traces


@pytest.fixture
def traces():
    return synthetic_traces(3, [40, 25, 60], seed=5)


def test_round_trip_keeps_every_field(traces, tmp_path: Path) -> None:
    p = write_traces(tmp_path / "t.parquet", traces)
    back = read_traces(p)
    fields = ("trajectory", "step", "time_s", "obs", "gates", "shares", "action", "action_probs")
    fields += (
        "value",
        "reward",
        "position",
        "wind_local",
        "wind_global",
        "coverage",
        "clearance_m",
    )
    for name in fields:
        np.testing.assert_allclose(
            getattr(back, name), getattr(traces, name), rtol=1e-6, err_msg=name
        )
    assert list(back.outcome) == list(traces.outcome)
    assert back.meta.groups == traces.meta.groups and back.meta.steps_per_second == 10
    assert set(back.reward_components) == set(traces.meta.reward_components)
    assert back.slices()[1] == slice(40, 65)
    md = json.loads(pq.ParquetFile(p).schema_arrow.metadata[META_KEY])
    assert md["schema_version"] == SCHEMA_VERSION and md["groups"]["wind"] == [6, 9]
    assert pq.ParquetFile(p).schema_arrow.names == expected_columns(traces.meta)


def _rewrite(src: Path, dst: Path, drop: tuple[str, ...] = (), meta: dict | None = None) -> Path:
    t = pq.read_table(src)
    t = t.drop_columns(list(drop))
    md = dict(t.schema.metadata)
    if meta is not None:
        md[META_KEY] = json.dumps(meta)
    pq.write_table(t.replace_schema_metadata(md), dst)
    return dst


def test_reader_names_what_is_wrong(traces, tmp_path: Path) -> None:
    good = write_traces(tmp_path / "t.parquet", traces)
    with pytest.raises(GatetraceError, match="does not exist"):
        read_traces(tmp_path / "nope.parquet")
    (tmp_path / "junk.parquet").write_text("not parquet")
    with pytest.raises(GatetraceError, match="not a readable Parquet"):
        read_traces(tmp_path / "junk.parquet")
    with pytest.raises(GatetraceError, match=r"lacks the columns gate_wind, clearance_m"):
        read_traces(_rewrite(good, tmp_path / "a.parquet", drop=("gate_wind", "clearance_m")))
    md = json.loads(pq.ParquetFile(good).schema_arrow.metadata[META_KEY])
    with pytest.raises(GatetraceError, match="schema version 99"):
        read_traces(_rewrite(good, tmp_path / "b.parquet", meta={**md, "schema_version": 99}))
    with pytest.raises(GatetraceError, match="steps_per_second"):
        read_traces(_rewrite(good, tmp_path / "c.parquet", meta={**md, "steps_per_second": 2.5}))
    del md["groups"]
    with pytest.raises(GatetraceError, match="lacks the field"):
        read_traces(_rewrite(good, tmp_path / "d.parquet", meta=md))
    t = pq.read_table(good)
    pq.write_table(t.replace_schema_metadata({}), tmp_path / "e.parquet")
    with pytest.raises(GatetraceError, match="no gatetrace metadata"):
        read_traces(tmp_path / "e.parquet")


def _damage_data(path: Path, fill: bytes) -> Path:
    """Overwrite every data page of the Parquet file ``path`` with ``fill``, keeping its footer
    (schema and metadata) intact, as a bad copy or disk could."""
    raw = bytearray(path.read_bytes())
    footer = int.from_bytes(raw[-8:-4], "little")
    raw[4 : len(raw) - 8 - footer] = fill * (len(raw) - 12 - footer)
    path.write_bytes(bytes(raw))
    return path


@pytest.mark.parametrize("fill", [b"\xff", b"\x00"])
def test_reader_names_a_file_whose_data_is_damaged(traces, tmp_path: Path, fill) -> None:
    bad = _damage_data(write_traces(tmp_path / "t.parquet", traces), fill)
    assert pq.ParquetFile(bad).schema_arrow.metadata[META_KEY]  # the footer still reads
    with pytest.raises(GatetraceError, match=r"t\.parquet is damaged: its data cannot be read"):
        read_traces(bad)


@settings(
    max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(st.data())
def test_a_damaged_page_that_still_decodes_is_named_not_read(traces, tmp_path: Path, data) -> None:
    """Bytes changed inside a compressed data page that still decodes were read as other numbers
    without a word (observations of 1e-27 in place of 0.39, in a pretrained run's traces):
    each page now carries its CRC-32, which reading checks."""
    path = write_traces(tmp_path / "t.parquet", traces)
    raw = bytearray(path.read_bytes())
    rg = pq.ParquetFile(path).metadata.row_group(0)
    j = data.draw(st.integers(0, rg.num_columns - 1), label="column")
    c = rg.column(j)
    start = c.dictionary_page_offset or c.data_page_offset
    # (past the page header, whose own fields decide whether the page can be found at all)
    at = data.draw(st.integers(start + c.total_compressed_size // 2,
                               start + c.total_compressed_size - 1), label="byte")  # fmt: skip
    raw[at] ^= data.draw(st.integers(1, 255), label="flip")
    path.write_bytes(bytes(raw))
    try:
        read_traces(path)
    except GatetraceError as exc:
        assert "t.parquet is damaged: its data cannot be read" in str(exc), exc
        return
    # (read without a word only where the numbers are the ones written: a changed byte the data
    # does not depend on)
    assert pq.read_table(path).equals(pq.read_table(write_traces(tmp_path / "u.parquet", traces)))


def test_writer_rejects_malformed_and_leaves_nothing(traces, tmp_path: Path) -> None:
    target = tmp_path / "t.parquet"
    traces.step[5] = 9
    with pytest.raises(GatetraceError, match="trajectory 0 has steps"):
        write_traces(target, traces)
    traces.step[5] = 5
    traces.gates[0, 0] = 1.5
    with pytest.raises(GatetraceError, match="outside"):
        write_traces(target, traces)
    traces.gates[0, 0] = 0.5
    traces.action[3, 1] = 3  # three choices per axis: 0, 1, 2
    with pytest.raises(GatetraceError, match="actions outside"):
        write_traces(target, traces)
    traces.action[3, 1] = 1
    p0 = float(traces.action_probs[2, 0, 0])
    traces.action_probs[2, 0, 0] = -0.1
    with pytest.raises(GatetraceError, match="action probabilities outside"):
        write_traces(target, traces)
    traces.action_probs[2, 0, 0] = p0
    first = traces.outcome[0]
    traces.outcome[1] = "timeout" if first != "timeout" else "success"
    with pytest.raises(GatetraceError, match="trajectory 0 has more than one outcome"):
        write_traces(target, traces)
    traces.outcome[1] = first
    t0 = float(traces.time_s[4])
    traces.time_s[4] = t0 * 1000.0 + 1.0  # e.g. written in milliseconds
    with pytest.raises(GatetraceError, match=r"time_s is not step × dt_s \(dt_s 0.1 s; row 4"):
        write_traces(target, traces)
    traces.time_s[4] = float("nan")
    with pytest.raises(GatetraceError, match="time_s is not step × dt_s"):
        write_traces(target, traces)
    traces.time_s[4] = t0
    traces.obs = traces.obs[:, :3]
    with pytest.raises(GatetraceError, match="obs has shape"):
        write_traces(target, traces)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("key", "value", "needle"),
    [
        ("dt_s", "abc", "dt_s must be a positive number of seconds, got 'abc'"),
        ("dt_s", float("nan"), "dt_s must be a positive number"),
        ("dt_s", 0, "dt_s must be a positive number"),
        ("dt_s", -0.5, "dt_s must be a positive number"),
        ("dt_s", 0.2, "steps_per_second 10 and dt_s 0.2 disagree"),
        ("steps_per_second", 4, "steps_per_second 4 and dt_s 0.1 disagree"),
        ("reward_components", 5, "reward_components must be a list of distinct names, got 5"),
        ("reward_components", ["a", "a"], "reward_components must be a list of distinct"),
        ("action_nvec", [], r"action_nvec must be a list of 1 to 64 choice counts.*got \[\]"),
        ("action_nvec", ["a"], "action_nvec must be a list"),
        ("action_nvec", [0, 0, 0], "action_nvec must be a list"),
        ("action_nvec", 3, "action_nvec must be a list"),
        ("action_start", [0, 0], r"action_start must be a list of 3 whole numbers .*got \[0, 0\]"),
        ("action_start", [-1, 0.5, 0], "action_start must be a list of 3 whole numbers"),
        ("action_start", [True, 0, 0], "action_start must be a list of 3 whole numbers"),
        ("action_start", "-1", "action_start must be a list of 3 whole numbers"),
        ("action_start", [2**63 - 2, 0, 0], "action_start must be a list of 3 whole numbers"),
        ("extra", "x", "extra must be a JSON object, got 'x'"),
        ("config", [1], "config must be a JSON object"),
        ("seed", "abc", "seed must be an integer or null"),
        ("schema_version", True, "has schema version True; this gatetrace reads version 1"),
        ("schema_version", 1.0, "has schema version 1.0; this gatetrace reads version 1"),
        ("model_sha256", 5, "model_sha256 must be text or null, got 5"),
        ("groups", {"goal": [0, 3], "kin": [2, 6]}, "groups: observation group 'kin'"),
        # (JSON's Infinity reads as a float; a group that is not a pair is not indexed)
        ("groups", {"goal": [float("inf"), 3]}, r"groups: observation group 'goal' must be"),
        ("groups", {"goal": [float("-inf"), 3]}, r"groups: observation group 'goal' must be"),
        ("groups", {"goal": {"a": 1}}, r"groups: observation group 'goal' must be"),
        # a damaged file asking for 10^8 observation columns: refused at once, not listed
        ("groups", {"a": [0, 10**8]}, r"declares 100000000 observation entries in 1 groups"),
    ],
)
def test_reader_names_a_malformed_metadata_field(traces, tmp_path: Path, key, value, needle):
    good = write_traces(tmp_path / "t.parquet", traces)
    md = json.loads(pq.ParquetFile(good).schema_arrow.metadata[META_KEY])
    bad = _rewrite(good, tmp_path / "bad.parquet", meta={**md, key: value})
    with pytest.raises(GatetraceError, match=needle) as info:
        read_traces(bad)
    assert str(bad) in str(info.value)  # the message names the file


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"reward_components": ("",)}, "reward_components must be a list of distinct names"),
        ({"reward_components": (5,)}, "reward_components must be a list of distinct names"),
        ({"steps_per_second": 3}, "steps_per_second 3 and dt_s 0.1 disagree"),
        ({"seed": "x"}, "seed must be an integer or null"),
        ({"model_sha256": 5}, "model_sha256 must be text or null"),
        ({"action_start": (-1, -1)}, "action_start must be a list of 3 whole numbers"),
    ],
)
def test_writer_refuses_metadata_the_reader_would_refuse(
    traces, tmp_path: Path, change, needle
) -> None:
    import dataclasses

    comps = change.get("reward_components", traces.meta.reward_components)
    bad = dataclasses.replace(
        traces,
        meta=dataclasses.replace(traces.meta, **change),
        reward_components={c: traces.reward for c in comps},
    )
    with pytest.raises(GatetraceError, match=f"traces for t.parquet: {needle}"):
        write_traces(tmp_path / "t.parquet", bad)
    assert list(tmp_path.iterdir()) == []


def test_reader_says_a_folder_is_not_a_trace_file(tmp_path: Path) -> None:
    with pytest.raises(GatetraceError, match=r"is a folder, not a trace file"):
        read_traces(tmp_path)


@pytest.mark.parametrize(
    ("column", "value"),
    [("trajectory", 2.5), ("step", 58.5), ("action_0", 1.7), ("action_2", float("nan"))],
)
def test_reader_refuses_a_fraction_in_a_whole_number_column(
    traces, tmp_path: Path, column, value
) -> None:
    import pyarrow as pa

    t = pq.read_table(write_traces(tmp_path / "t.parquet", traces))
    i = t.schema.get_field_index(column)
    x = t.column(column).to_numpy().astype(np.float64)  # another tool's file: floats
    pq.write_table(t.set_column(i, column, pa.array(x)), tmp_path / "w.parquet")
    back = read_traces(tmp_path / "w.parquet")  # whole numbers as floats read as before
    assert np.array_equal(back.trajectory, traces.trajectory)
    assert np.array_equal(back.step, traces.step) and np.array_equal(back.action, traces.action)
    x[-1] = value  # (a fraction was cut to the integer below it without a word)
    pq.write_table(t.set_column(i, column, pa.array(x)), tmp_path / "f.parquet")
    with pytest.raises(
        GatetraceError, match=rf"column {column} holds 1 value that is not a whole number"
    ):
        read_traces(tmp_path / "f.parquet")


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        # trajectory ids of one's own (e.g. episode seeds) past the int32 column
        ({"trajectory": lambda t: t.trajectory.astype(np.int64) * 2**40}, "column trajectory"),
        ({"action": lambda t: t.action + 0.5}, "column action_0"),
        ({"value": lambda t: np.array(["x"] * t.n_rows)}, "column value"),
    ],
)
def test_writer_names_a_column_that_does_not_fit_its_type(
    traces, tmp_path: Path, change, needle
) -> None:
    import dataclasses

    bad = dataclasses.replace(traces, **{k: f(traces) for k, f in change.items()})
    with pytest.raises(GatetraceError, match=rf"traces for t.parquet: {needle} does not fit"):
        write_traces(tmp_path / "t.parquet", bad)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        ({"city": {"buildings": [{"exterior": "x"}]}}, r"extra\['city'\] is not a City"),
        ({"city": 5}, r"extra\['city'\] is not a City"),
        ({"wind_map": {"x": [0, 1]}}, r"extra\['wind_map'\] must be"),
        ({"wind_map": {"x": [1, 0], "y": [0, 1], "speed": [[1, 1]] * 2}}, "extra.*increasing x"),
    ],
)
def test_writer_refuses_a_map_background_the_report_cannot_draw(
    traces, tmp_path: Path, extra, needle
) -> None:
    import dataclasses

    bad = dataclasses.replace(traces, meta=dataclasses.replace(traces.meta, extra=extra))
    with pytest.raises(GatetraceError, match=rf"traces for t.parquet: {needle}"):
        write_traces(tmp_path / "t.parquet", bad)
    assert list(tmp_path.iterdir()) == []


def test_metadata_written_with_sorted_keys_keeps_the_grouping(traces, tmp_path: Path) -> None:
    """Another tool's JSON writer may sort the keys: the groups stay in index order."""
    good = write_traces(tmp_path / "t.parquet", traces)
    t = pq.read_table(good)
    md = json.loads(t.schema.metadata[META_KEY])
    assert list(md["groups"]) != sorted(md["groups"])  # (goal, kinematics, wind, …)
    blob = json.dumps(md, sort_keys=True).encode()
    pq.write_table(t.replace_schema_metadata({META_KEY: blob}), tmp_path / "s.parquet")
    back = read_traces(tmp_path / "s.parquet")
    assert back.meta.groups == traces.meta.groups
    np.testing.assert_array_equal(back.gates, read_traces(good).gates)


def test_synthetic_trajectories_shorter_than_their_planted_lag() -> None:
    """A trajectory of fewer steps than a planted lag was a numpy broadcast error; its gate
    follows the first observation throughout, and the trace validates."""
    tr = synthetic_traces(2, [3, 40], seed=1, lags={"wind": 5})
    assert [s.stop - s.start for s in tr.slices().values()] == [3, 40]
    with pytest.raises(ValueError, match=r"planted lags must be whole numbers ≥ 0, got"):
        synthetic_traces(1, 20, lags={"wind": -1})


def test_reader_names_a_file_whose_footer_is_damaged(traces, tmp_path: Path, monkeypatch) -> None:
    """Damage in the footer that pyarrow reports with other exceptions than ArrowInvalid: a
    column name that is not UTF-8 (UnicodeDecodeError) and an unsupported type
    (ArrowNotImplementedError) were tracebacks."""
    import pyarrow as pa

    raw = bytearray(write_traces(tmp_path / "t.parquet", traces).read_bytes())
    footer = int.from_bytes(raw[-8:-4], "little")
    at = raw.index(b"clearance_m", len(raw) - 8 - footer)  # a name in the footer's schema
    raw[at] = 0xFE
    (tmp_path / "names.parquet").write_bytes(bytes(raw))
    with pytest.raises(GatetraceError, match=r"names.parquet is not a readable Parquet file"):
        read_traces(tmp_path / "names.parquet")

    def unsupported(*args, **kwargs):
        raise pa.ArrowNotImplementedError("Integers with more than 64 bits not implemented")

    monkeypatch.setattr(pq, "ParquetFile", unsupported)
    with pytest.raises(GatetraceError, match=r"t.parquet is not a readable Parquet file"):
        read_traces(tmp_path / "t.parquet")


def test_reader_names_an_outcome_that_is_not_text(traces, tmp_path: Path) -> None:
    import pyarrow as pa

    t = pq.read_table(write_traces(tmp_path / "t.parquet", traces))
    vals = [str(o).encode() for o in traces.outcome]
    vals[-1] = b"succ\xfe"  # bytes a damaged (or other tool's) file holds as text
    col = pa.array(vals, pa.binary()).view(pa.string())
    i = t.schema.get_field_index("outcome")
    pq.write_table(t.set_column(i, t.schema.field(i), col), tmp_path / "u.parquet")
    with pytest.raises(GatetraceError, match=r"u.parquet: column outcome is not readable text"):
        read_traces(tmp_path / "u.parquet")


_LEAF = (
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.text(max_size=4)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.integers(-(2**31), 2**31).map(np.int64) | st.floats(width=32).filter(np.isfinite)
    .map(np.float32)
)  # fmt: skip
_JSON = st.recursive(
    _LEAF, lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=3), c, max_size=3),
    max_leaves=8,
)  # fmt: skip


@st.composite
def _any_traces(draw: st.DrawFn) -> Traces:
    """A valid Traces of any grouping, action heads, components, lengths, ids and metadata;
    its values those a float32 column holds (NaN and ±inf too)."""
    k = draw(st.integers(1, 3))
    names = draw(st.lists(st.from_regex(r"[a-z][a-z0-9_]{0,4}", fullmatch=True),
                          min_size=k, max_size=k, unique=True))  # fmt: skip
    groups = GroupSpec.from_sizes(names, draw(st.lists(st.integers(1, 3), min_size=k, max_size=k)))
    nvec = tuple(draw(st.lists(st.integers(2, 4), min_size=1, max_size=3)))
    comps = tuple(draw(st.lists(st.text(min_size=1, max_size=3), max_size=3, unique=True)))
    sps = draw(st.sampled_from([1, 2, 4, 10]))
    lengths = draw(st.lists(st.integers(1, 4), min_size=1, max_size=3))
    ids = sorted(draw(st.lists(st.integers(0, 2**31 - 1), min_size=len(lengths),
                               max_size=len(lengths), unique=True)))  # fmt: skip
    n = sum(lengths)
    step = np.concatenate([np.arange(m) for m in lengths])

    def arr(shape: tuple[int, ...], el: Any = None) -> np.ndarray:
        size = int(np.prod(shape))
        el = st.floats(width=32) if el is None else el
        return np.array(draw(st.lists(el, min_size=size, max_size=size))).reshape(shape)

    unit = st.floats(0, 1, width=32)
    gates = arr((n, len(names)), unit)
    eps = draw(st.floats(1e-8, 1e-2))  # any policy's gate_eps
    shares = (gates / (gates.sum(axis=1, keepdims=True) + eps)).astype(np.float32)
    outs = draw(st.lists(st.text(max_size=4), min_size=len(lengths), max_size=len(lengths)))
    no_map = st.text(max_size=4).filter(lambda s: s not in ("city", "wind_map"))
    meta = TraceMeta(
        groups=groups, steps_per_second=sps, dt_s=1.0 / sps, reward_components=comps,
        action_nvec=nvec, variant=draw(st.text(max_size=4)),
        seed=draw(st.none() | st.integers(0, 2**63)),
        model_sha256=draw(st.none() | st.text(max_size=4)),
        package_version=draw(st.text(max_size=4)),
        config=draw(st.dictionaries(st.text(max_size=3), _JSON, max_size=3)),
        extra=draw(st.dictionaries(no_map, _JSON, max_size=3)),
    )  # fmt: skip
    return Traces(
        meta=meta,
        trajectory=np.repeat(ids, lengths), step=step, time_s=step / sps,
        obs=arr((n, groups.obs_dim)), gates=gates, shares=shares,
        action=np.stack([arr((n,), st.integers(0, v - 1)) for v in nvec], axis=1),
        action_probs=arr((n, len(nvec), max(nvec)), unit), value=arr((n,)), reward=arr((n,)),
        reward_components={c: arr((n,)) for c in comps},
        position=arr((n, 3), st.floats()), wind_local=arr((n, 3)), wind_global=arr((n, 3)),
        coverage=arr((n,)), clearance_m=arr((n,)),
        outcome=np.repeat(np.array(outs, dtype=object), lengths),
    )  # fmt: skip


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_any_traces())
def test_any_valid_traces_read_back_equal(tr: Traces) -> None:
    # (NumPy numbers in the metadata's config or extra read back as text, np.float32(0.5) as
    # '0.5'; they read back as the numbers they are)
    with tempfile.TemporaryDirectory() as d:
        back = read_traces(write_traces(Path(d) / "t.parquet", tr))
    assert back.meta == tr.meta
    for name in ("trajectory", "step", "time_s", "obs", "gates", "shares", "action",
                 "action_probs", "value", "reward", "position", "wind_local", "wind_global",
                 "coverage", "clearance_m"):  # fmt: skip
        np.testing.assert_array_equal(getattr(back, name), getattr(tr, name), err_msg=name)
    assert list(back.outcome) == list(tr.outcome)
    assert list(back.reward_components) == list(tr.meta.reward_components)
    for c, x in tr.reward_components.items():
        np.testing.assert_array_equal(back.reward_components[c], x, err_msg=c)


@pytest.mark.parametrize(
    "extra", [{"x": float("nan")}, {"x": [1.0, float("inf")]}, {"when": object()}]
)
def test_metadata_that_is_not_json_is_refused(traces, tmp_path: Path, extra) -> None:
    # (an object was stored as its str() and NaN as a bare NaN that strict JSON readers refuse)
    traces.meta.extra = extra
    with pytest.raises(GatetraceError, match="the metadata's extra must be JSON"):
        write_traces(tmp_path / "t.parquet", traces)
    traces.meta.extra, traces.meta.config = {}, {"env": {"x": float("nan")}}
    with pytest.raises(GatetraceError, match="the metadata's config must be JSON"):
        write_traces(tmp_path / "t.parquet", traces)
    assert list(tmp_path.iterdir()) == []


def test_an_outcome_holding_a_nul_reads_back_whole(traces, tmp_path: Path) -> None:
    # (pyarrow cut the NumPy text the writer gave it at its first NUL: 'a\x00b' read back 'a',
    # and two outcomes that differ after one read back the same)
    names = {0: "a\x00b", 1: "\x00c", 2: "d\x00"}
    traces.outcome = np.array([names[int(t)] for t in traces.trajectory], dtype=object)
    back = read_traces(write_traces(tmp_path / "t.parquet", traces))
    assert back.outcomes() == names


@pytest.mark.parametrize(
    ("column", "value"),
    [("gates", np.nan), ("gates", np.inf), ("shares", np.nan), ("shares", -np.inf)],
)
def test_a_gate_or_share_that_is_not_finite_is_one_error_naming_column_and_row(
    traces, tmp_path: Path, column: str, value: float
) -> None:
    """A NaN gate passed the [0, 1] check (NaN compares false) and was kept: the report then
    called the constant-check of its gates "gated" and every pooled statistic undefined. A
    gate is a policy's output in [0, 1]; a NaN one is a damaged model, refused where a trace
    is written or read, naming the file, the column and the row."""
    import pyarrow as pa

    good = write_traces(tmp_path / "good.parquet", traces)
    getattr(traces, column)[41, 2] = value  # trajectory 1, step 1; group 2 is wind
    name = f"{column[:-1]}_wind"
    want = rf"column {name} holds a NaN or infinite value at row 41 \(trajectory 1, step 1\)"
    with pytest.raises(GatetraceError, match=r"traces for bad.parquet: " + want):
        write_traces(tmp_path / "bad.parquet", traces)
    assert not (tmp_path / "bad.parquet").exists()
    # a file of another tool holding one: refused by the reader too
    table = pq.read_table(good)
    i = table.schema.get_field_index(name)
    col = table.column(i).to_numpy().copy()
    col[41] = value
    pq.write_table(table.set_column(i, table.schema.field(i), pa.array(col)), good)
    with pytest.raises(GatetraceError, match=rf"trace file {good}: " + want):
        read_traces(good)


def test_traces_read_with_their_checksum_are_those_of_the_file(traces, tmp_path: Path) -> None:
    """The report and analysis read a trace file once for its traces and its SHA-256 (they
    hashed it again after reading it); the same traces, the same checksum, the same errors."""
    from gatetrace._io import sha256_file
    from gatetrace.trace.schema import read_traces_sha256

    p = write_traces(tmp_path / "t.parquet", traces)
    back, sha = read_traces_sha256(p)
    assert sha == sha256_file(p)
    want = read_traces(p)
    for name in ("obs", "gates", "shares", "action_probs", "position", "time_s"):
        np.testing.assert_array_equal(getattr(back, name), getattr(want, name), err_msg=name)
    assert list(back.outcome) == list(want.outcome) and back.meta.to_dict() == want.meta.to_dict()
    (tmp_path / "junk.parquet").write_text("not parquet")
    bad = _damage_data(write_traces(tmp_path / "d.parquet", traces), b"\xff")
    for path, needle in (
        (tmp_path / "nope.parquet", "nope.parquet does not exist"),
        (tmp_path, "is a folder, not a trace file"),
        (tmp_path / "junk.parquet", "junk.parquet is not a readable Parquet file"),
        (bad, r"d\.parquet is damaged: its data cannot be read"),
    ):
        with pytest.raises(GatetraceError, match=needle):
            read_traces_sha256(path)


def test_shares_that_are_not_the_gates_shares_are_refused(traces, tmp_path: Path) -> None:
    """The share statistics read the shares, the correlations the gates: shares written from
    other numbers than the gates (by hand, another tool) were analysed as they were."""
    import dataclasses

    import pyarrow as pa

    # the policy's shares with any gate_eps in (0, 0.01] are taken, ε itself not being stored
    for eps in (1e-8, 1e-6, 1e-2):
        ok = dataclasses.replace(
            traces, shares=(traces.gates / (traces.gates.sum(1, keepdims=True) + eps))
        )
        write_traces(tmp_path / f"ok{eps}.parquet", ok)
    swapped = traces.shares.copy()
    swapped[7, [0, 1]] = swapped[7, [1, 0]]  # two groups' shares swapped at one step
    bad = dataclasses.replace(traces, shares=swapped)
    with pytest.raises(GatetraceError, match=r"the shares at row 7 \(trajectory 0, step 7\) are "
                       r"not the gates' shares g / \(Σg \+ ε\): shares goal "):  # fmt: skip
        write_traces(tmp_path / "t.parquet", bad)
    assert not (tmp_path / "t.parquet").exists()
    low = traces.gates / (traces.gates.sum(1, keepdims=True) + 0.05)  # proportional, ε too big
    with pytest.raises(GatetraceError, match="not the gates' shares"):
        write_traces(tmp_path / "t.parquet", dataclasses.replace(traces, shares=low))
    # another tool's file with the shares rewritten is refused on reading too
    t = pq.read_table(write_traces(tmp_path / "t.parquet", traces))
    i = t.schema.get_field_index("share_wind")
    x = t.column("share_wind").to_numpy().copy()
    x[30] = 0.5 * x[30] + 0.01
    pq.write_table(t.set_column(i, "share_wind", pa.array(x)), tmp_path / "w.parquet")
    with pytest.raises(GatetraceError, match=r"w.parquet: the shares at row 30 .*; 1 row so$"):
        read_traces(tmp_path / "w.parquet")


@settings(max_examples=40, deadline=None)
@given(
    variant=st.sampled_from(["ungated", "constrained", "unconstrained"]),
    eps=st.sampled_from([1e-8, 1e-6, 1e-3, 1e-2]),
    sizes=st.lists(st.integers(1, 3), min_size=1, max_size=4),
    scale=st.sampled_from([1.0, 1e2, 1e4]),  # 1e4: gates of 0 and 1, whole rows of 0
    seed=st.integers(0, 2**16),
)
def test_the_policys_own_gates_and_shares_pass_the_shares_check(
    variant: str, eps: float, sizes: list[int], scale: float, seed: int
) -> None:
    """What the policy's gate writes into a trace (float32 gates and shares, any gate_eps, one
    group or several, the ungated variant's ones, saturated gates, tiny ones, all-zero rows)
    are the gates' shares to the check."""
    from types import SimpleNamespace

    import torch

    from gatetrace.policy.config import PolicyConfig
    from gatetrace.policy.network import GroupEncoder
    from gatetrace.trace.schema import _check_shares_of_gates

    groups = GroupSpec.from_sizes([f"g{i}" for i in range(len(sizes))], sizes)
    cfg = PolicyConfig(groups=groups, variant=variant, gate_eps=eps, gate_hidden=8)
    torch.manual_seed(seed)
    with torch.no_grad():
        _, gates, shares, _ = GroupEncoder(cfg)(torch.randn(64, groups.obs_dim) * scale)
    n = gates.shape[0]
    where = SimpleNamespace(meta=SimpleNamespace(groups=groups), trajectory=np.zeros(n),
                            step=np.arange(n))  # fmt: skip
    g, s = gates.numpy(), shares.numpy()
    assert g.dtype == s.dtype == np.float32
    _check_shares_of_gates(g.astype(np.float64), s.astype(np.float64), where, "policy")  # type: ignore[arg-type]
    # and the check is not blind to them: at a step of two shares above 0.001, the larger
    # moved by 1 % of itself is refused (no longer proportional to the gates)
    second = np.sort(s, axis=1)[:, -2] if len(sizes) > 1 else np.zeros(n)
    k = int(np.argmax(second))
    s2 = s.astype(np.float64)
    s2[k, int(np.argmax(s[k]))] *= 0.99
    if second[k] > 1e-3:
        with pytest.raises(GatetraceError, match=f"the shares at row {k} "):
            _check_shares_of_gates(g.astype(np.float64), s2, where, "policy")  # type: ignore[arg-type]


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="counts threads in /proc")
def test_reading_traces_starts_no_thread(traces, tmp_path: Path) -> None:
    """A read on Arrow's thread pools left workers that, still running as the process exited,
    aborted it (exit 134, "terminate called without an active exception") after a command
    that had finished. In a fresh process (an earlier test's read would have started the pools
    here already) a read leaves the thread count as it was."""
    import subprocess
    import sys

    for name in ("a", "b"):  # (both readers: from the path, and from the bytes with checksum)
        write_traces(tmp_path / f"{name}.parquet", synthetic_traces(20, 500, seed=1))
    code = (
        "import os, sys\n"
        "from gatetrace.trace.schema import read_traces, read_traces_sha256\n"
        "n = lambda: len(os.listdir('/proc/self/task'))\n"
        "before = n()\n"
        "read_traces(sys.argv[1]); read_traces_sha256(sys.argv[2])\n"
        "print(before, n())\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "a.parquet"), str(tmp_path / "b.parquet")],
        capture_output=True, text=True, check=True, timeout=120,
    ).stdout.split()  # fmt: skip
    assert out[0] == out[1], f"threads before and after the reads: {out}"


def test_columns_the_schema_does_not_name_are_passed_over(traces, tmp_path: Path) -> None:
    """docs/traces.md said nothing of a column another tool added: it is not read, and a file
    written from what was read is the file without it."""
    import pyarrow as pa

    path = write_traces(tmp_path / "t.parquet", traces)
    table = pq.read_table(path)
    added = table.append_column("__index_level_0__", pa.array(np.arange(table.num_rows)))
    added = added.append_column("note", pa.array(["x"] * table.num_rows))
    pq.write_table(added.replace_schema_metadata(table.schema.metadata), tmp_path / "a.parquet")
    back = write_traces(tmp_path / "b.parquet", read_traces(tmp_path / "a.parquet"))
    assert back.read_bytes() == path.read_bytes()


def test_a_file_filtered_by_trajectory_reads_and_is_analysed_with_its_ids(tmp_path) -> None:
    # (docs: ids that skip some, as in a file filtered by trajectory, read as they are)
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from gatetrace.analysis.protocol import analyze_traces
    from gatetrace.trace.synthetic import synthetic_traces

    path = write_traces(tmp_path / "t.parquet", synthetic_traces(3, 40, seed=2))
    table = pq.read_table(path)
    kept = table.filter(pc.not_equal(table["trajectory"], 1))
    pq.write_table(kept.replace_schema_metadata(table.schema.metadata), tmp_path / "f.parquet")
    back = read_traces(tmp_path / "f.parquet")
    assert sorted(back.slices()) == [0, 2]
    rows = analyze_traces(back).to_dict()["alignment"]
    assert {r["trajectory"] for r in rows} == {0, 2}


@pytest.mark.parametrize(
    ("args", "kwargs", "message"),
    [
        ((2, [300]), {}, r"n_steps must be a whole number ≥ 1 or 2 of them \(one per trajectory\)"),
        ((2, [30, 0]), {}, r"n_steps must be a whole number ≥ 1 or 2 of them"),
        ((2, 0), {}, r"n_steps must be"),
        ((0, 30), {}, r"n_trajectories must be a whole number ≥ 1, got 0"),
        ((2, 30), {"steps_per_second": 0}, r"steps_per_second must be a whole number ≥ 1"),
        ((2, 30), {"gain": float("nan")}, r"gain must be a finite number, got nan"),
    ],
)
def test_synthetic_traces_refuse_counts_that_do_not_fit(args, kwargs, message: str) -> None:
    # (two trajectories of the lengths [300] gave one without a word; a length 0 was an
    # IndexError, no trajectories numpy's "need at least one array", 0 steps per second a
    # ZeroDivisionError, a NaN gain NaN gates)
    from gatetrace.trace.synthetic import synthetic_traces

    with pytest.raises(ValueError, match=f"^{message}"):
        synthetic_traces(*args, **kwargs)
    assert len(synthetic_traces(2, [5, 7]).slices()) == 2
