"""Sensor faults injected into what the policy sees, and the streaming alignment monitor."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gatetrace.analysis.alignment import spearman
from gatetrace.analysis.monitor import (
    MonitorConfig,
    calibrate_thresholds,
    compare_traces,
    cusum,
    cusum_alarms,
    drift_statistic,
    monitor_trajectory,
    reward_drop,
    rolling_mean,
    rolling_spearman,
)
from gatetrace.analysis.undefined import Undefined
from gatetrace.cli import main
from gatetrace.errors import GatetraceError
from gatetrace.groups import URBAN_DRONE_GROUPS as G
from gatetrace.groups import GroupSpec
from gatetrace.policy import GroupGatedPolicy, policy_preset
from gatetrace.trace import read_traces, write_traces
from gatetrace.trace.faults import (
    STREAM_FAULT,
    Fault,
    fault_columns,
    inject_faults,
    parse_fault,
)
from gatetrace.trace.rollout import RolloutConfig, rollout
from gatetrace.trace.schema import TRUE_OBS_SCHEMA_VERSION
from gatetrace.train.checkpoint import save_model
from gatetrace.wind import base as wind_base

DT = 0.5  # s per step (the urban env's default)


def _obs(t: int = 40, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (t, G.obs_dim)).astype(np.float32)


# --- faults ------------------------------------------------------------------------------


def test_the_compact_syntax_reads_back_from_its_spec() -> None:
    for text in (
        "wind:stuck@20",
        "distance:noisy@30,std=0.2",
        "position:delayed@20-60,delay=2",
        "wind+obs_15:offset@10.5,bias=-0.3",
    ):
        f = parse_fault(text)
        assert parse_fault(f.spec()) == f
        assert Fault.from_dict(json.loads(json.dumps(f.to_dict()))) == f
    # every digit of a time, and no exponent whose '-' would read as the start's end
    for start, end in ((1234567.0, None), (0.1234567, 12.3456789), (1e-05, 2.5e-05)):
        f = Fault(("wind",), "stuck", start, end)
        assert parse_fault(f.spec()) == f
    assert parse_fault("wind:stuck@1e-3-2e1") == Fault(("wind",), "stuck", 0.001, 20.0)
    f = parse_fault("position:delayed@20-60,delay=2")
    assert (f.targets, f.kind, f.start_s, f.end_s, f.delay_s) == (
        ("position",),
        "delayed",
        20,
        60,
        2,
    )


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("wind", "must read TARGETS:KIND@START"),
        ("wind:frozen@20", "kind 'frozen' is not one of stuck, noisy, delayed, offset"),
        ("wind:stuck", "the start time is missing"),
        ("wind:stuck@soon", "the start time 'soon' is not a number"),
        ("wind:stuck@-5", "the start time must be ≥ 0 s"),
        ("wind:stuck@20-10", r"end \(10 s\) must come after its start \(20 s\)"),
        ("wind:stuck@20-x", "the end time 'x' is not a number"),
        ("wind:noisy@20", "a noisy fault needs std=VALUE"),
        ("wind:delayed@20", "a delayed fault needs delay=VALUE"),
        ("wind:offset@20", "an offset fault needs bias=VALUE"),
        ("wind:offset@20,bias=1,std=2", "an offset fault takes no std"),
        ("wind:stuck@20,std=0.1", "a stuck fault takes no std"),
        ("wind:noisy@20,std=0.1,delay=1", "a noisy fault takes no delay"),
        ("wind:noisy@20,sigma=0.1", "unknown parameter 'sigma'"),
        ("wind:noisy@20,std=0.1,std=0.2", "std is given twice"),
        ("wind:noisy@20,std=-1", "std must be > 0"),
        ("wind:noisy@20,std=nan", "std 'nan' is not a finite number"),
        ("wind:noisy@20,std", "'std' is not KEY=VALUE"),
        ("wind+:stuck@20", "an empty target"),
    ],
)
def test_a_bad_fault_is_one_error_naming_the_part(text: str, needle: str) -> None:
    with pytest.raises(GatetraceError, match=needle):
        parse_fault(text)


def test_targets_are_groups_or_columns() -> None:
    assert fault_columns(parse_fault("wind+obs_15:stuck@1"), G).tolist() == [6, 7, 8, 15]
    with pytest.raises(GatetraceError, match="target 'gps' is neither an observation group"):
        fault_columns(parse_fault("gps:stuck@1"), G)
    with pytest.raises(GatetraceError, match="nor a column obs_00 … obs_15"):
        fault_columns(parse_fault("obs_16:stuck@1"), G)


def test_stuck_holds_the_value_at_its_start_until_its_end() -> None:
    x = _obs()
    y = inject_faults(x, ["wind:stuck@5-12"], G, DT)  # steps 10 … 23
    np.testing.assert_array_equal(y[:10], x[:10])
    np.testing.assert_array_equal(y[10:24, 6:9], np.broadcast_to(x[10, 6:9], (14, 3)))
    np.testing.assert_array_equal(y[24:], x[24:])
    np.testing.assert_array_equal(np.delete(y, [6, 7, 8], axis=1), np.delete(x, [6, 7, 8], axis=1))


def test_delayed_shifts_by_exactly_d_steps() -> None:
    x = _obs(60)
    y = inject_faults(x, ["position:delayed@10,delay=1.5"], G, DT)  # 3 steps, from step 20
    np.testing.assert_array_equal(y[:20], x[:20])
    np.testing.assert_array_equal(y[20:, 9:12], x[17:-3, 9:12])
    early = inject_faults(x, ["obs_15:delayed@0.5,delay=2"], G, DT)  # step 1, lag 4
    np.testing.assert_array_equal(early[1:4, 15], np.full(3, x[0, 15]))  # before any reading
    np.testing.assert_array_equal(early[4:, 15], x[:-4, 15])
    with pytest.raises(GatetraceError, match=r"delay 0.3 s is not a whole number of steps of 0.5"):
        inject_faults(x, ["position:delayed@10,delay=0.3"], G, DT)


def test_a_delay_longer_than_the_flight_holds_the_first_reading_without_the_memory() -> None:
    # (the buffer was made for the whole delay up front: 2·10¹² readings, a MemoryError)
    x = _obs(30)
    y = inject_faults(x, ["position:delayed@5,delay=1e12"], G, DT)
    np.testing.assert_array_equal(y[:10], x[:10])
    np.testing.assert_array_equal(y[10:, 9:12], np.broadcast_to(x[0, 9:12], (20, 3)))


def test_noise_is_seeded_per_trajectory_and_deterministic() -> None:
    x = np.zeros((2000, 2, G.obs_dim), np.float32)
    y = inject_faults(x, ["distance:noisy@0,std=0.2"], G, DT, seeds=np.array([5, 6]))
    assert 0.19 < y[:, :, 15].std() < 0.21 and abs(y[:, :, 15].mean()) < 0.01
    np.testing.assert_array_equal(y[:, :, :15], 0.0)
    again = inject_faults(x[:, 1], ["distance:noisy@0,std=0.2"], G, DT, seeds=6)
    np.testing.assert_array_equal(again, y[:, 1])  # (trajectory 6 alone: the same noise)
    other = inject_faults(x[:, 1], ["distance:noisy@0,std=0.2"], G, DT, seeds=7)
    assert not np.array_equal(other, again)
    # one seed for n trajectories: trajectory i gets seed + i, as in a rollout
    np.testing.assert_array_equal(inject_faults(x, ["distance:noisy@0,std=0.2"], G, DT, 5), y)
    # the fault stream is none of the wind's and policy's
    assert STREAM_FAULT not in {
        getattr(wind_base, n) for n in wind_base.__all__ if n[:7] == "STREAM_"
    }


def test_offset_adds_its_bias_and_the_true_obs_is_kept() -> None:
    x = _obs()
    keep = x.copy()
    y = inject_faults(x, ["signal:offset@2,bias=0.25", "signal:stuck@10"], G, DT)
    np.testing.assert_array_equal(x, keep)  # the input (the true observation) is untouched
    np.testing.assert_allclose(y[4:20, 12], x[4:20, 12] + 0.25, rtol=1e-6)
    np.testing.assert_allclose(y[20:, 12], x[20, 12] + 0.25, rtol=1e-6)  # in the order given


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    kind=st.sampled_from(["stuck", "noisy@", "delayed", "offset"]),
    group=st.sampled_from(G.names),
    start=st.integers(0, 30),
    length=st.one_of(st.none(), st.integers(1, 20)),
    seed=st.integers(0, 2**31),
)
def test_a_fault_changes_only_its_columns_on_its_active_steps(kind, group, start, length, seed):
    param = {"stuck": "", "noisy@": ",std=0.3", "delayed": ",delay=1", "offset": ",bias=0.1"}[kind]
    end = "" if length is None else f"-{(start + length) * DT:g}"
    spec = f"{group}:{kind.rstrip('@')}@{start * DT:g}{end}{param}"
    x = _obs(50, seed % 1000)
    y = inject_faults(x, [spec], G, DT, seeds=seed)
    active = np.zeros(50, bool)
    active[start : None if length is None else start + length] = True
    cols = np.zeros(G.obs_dim, bool)
    cols[G.groups[G.names.index(group)].slice] = True
    np.testing.assert_array_equal(y[~active], x[~active])
    np.testing.assert_array_equal(y[:, ~cols], x[:, ~cols])
    np.testing.assert_array_equal(inject_faults(x, [spec], G, DT, seeds=seed), y)
    # and the faulted columns on the active steps are what the kind makes of them (an
    # injector that did nothing passed the lines above)
    steps = np.flatnonzero(active)
    seen, true = y[np.ix_(steps, cols)], x[np.ix_(steps, cols)]
    if kind == "stuck":  # x_{t0} held; every later reading differed (uniform draws)
        np.testing.assert_array_equal(seen, np.broadcast_to(x[start, cols], seen.shape))
        assert (seen[1:] != true[1:]).all()
    elif kind == "noisy@":  # x_t + 0.3 ε_t, ε_t standard normal: every entry moved
        assert (seen != true).all()
        assert np.abs(seen - true).max() < 0.3 * 6
    elif kind == "delayed":  # x_{t−2} (x_0 before step 2)
        np.testing.assert_array_equal(seen, x[np.ix_(np.maximum(steps - 2, 0), cols)])
        moved = steps >= 2
        assert (seen[moved] != true[moved]).all()
    else:
        np.testing.assert_array_equal(seen, true + np.float32(0.1))
        assert (seen != true).all()


# --- rollouts and the trace file ---------------------------------------------------------


@pytest.fixture(scope="module")
def policy() -> GroupGatedPolicy:
    torch.manual_seed(0)
    return GroupGatedPolicy(policy_preset("cpu"))


def _data_columns(path: Path) -> dict[str, bytes]:
    """Every column of a trace file, as its bytes (the metadata left out)."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    out = {}
    for name in table.column_names:
        x = np.asarray(table.column(name).to_numpy())
        out[name] = "\n".join(map(str, x)).encode() if x.dtype == object else x.tobytes()
    return out


def test_without_faults_the_trace_file_is_what_it_was(policy, tmp_path: Path) -> None:
    cfg = RolloutConfig(trajectories=2, max_steps=30, seed=3)
    a = write_traces(tmp_path / "a.parquet", rollout(policy, "small", cfg))
    b = write_traces(
        tmp_path / "b.parquet", rollout(policy, "small", dataclasses.replace(cfg, faults=()))
    )
    assert a.read_bytes() == b.read_bytes()
    assert RolloutConfig(faults=()) == RolloutConfig() and RolloutConfig().faults is None
    tr = read_traces(a)
    assert tr.obs_true is None and tr.meta.schema_version == 1
    assert "faults" not in tr.meta.config["rollout"]
    import pyarrow.parquet as pq

    assert not [c for c in pq.ParquetFile(a).schema_arrow.names if c.startswith("obs_true")]
    # (the two above are one config by construction.) The injector's path, with faults of
    # every kind whose window never opens (they start after the 15-s flight), gives the
    # rollout without faults column for column, byte for byte: the injector changes nothing
    # on a step it does not fault (its copy, its dtype, the delay's buffer)
    never = ("wind:stuck@100", "distance:noisy@100,std=0.2", "position:delayed@100,delay=1",
             "signal:offset@100,bias=0.3")  # fmt: skip
    c = write_traces(
        tmp_path / "c.parquet", rollout(policy, "small", dataclasses.replace(cfg, faults=never))
    )
    want, got = _data_columns(a), _data_columns(c)
    assert set(got) == set(want)  # (no obs_true column: nothing differed)
    for name, data in want.items():
        assert got[name] == data, name
    assert read_traces(c).meta.config["rollout"]["faults"][0]["spec"] == "wind:stuck@100"


def test_a_faulty_rollout_records_what_the_policy_saw_and_the_truth(tmp_path) -> None:
    from gatetrace.train.checkpoint import load_policy

    # (the shipped policy: it flies on where an untrained one crashes within 3 s)
    flier, _ = load_policy(
        Path(__file__).parents[1] / "src/gatetrace/data/pretrained/unconstrained"
    )
    clean = rollout(flier, "small", RolloutConfig(trajectories=1, max_steps=14, seed=3))
    cfg = RolloutConfig(trajectories=1, max_steps=14, seed=3, faults=("position:stuck@2",))
    tr = rollout(flier, "small", cfg)
    s0, c0 = tr.slices()[0], clean.slices()[0]
    assert s0.stop - s0.start == 14
    # before the fault the two flights are one; from step 4 the position seen is held
    np.testing.assert_array_equal(tr.obs[s0][:5], clean.obs[c0][:5])
    np.testing.assert_array_equal(tr.obs_true[s0][:5], clean.obs[c0][:5])
    held = tr.obs[s0][4:, 9:12]
    np.testing.assert_array_equal(held, np.broadcast_to(tr.obs_true[s0][4, 9:12], held.shape))
    assert not np.array_equal(tr.obs_true[s0][4:, 9:12], held)  # (the drone flies on)
    cols = [9, 10, 11]
    np.testing.assert_array_equal(np.delete(tr.obs, cols, 1), np.delete(tr.obs_true, cols, 1))
    path = write_traces(tmp_path / "f.parquet", tr)
    back = read_traces(path)
    assert back.meta.schema_version == TRUE_OBS_SCHEMA_VERSION
    np.testing.assert_array_equal(back.obs_true, tr.obs_true.astype(np.float32))
    assert back.meta.config["rollout"]["faults"][0]["spec"] == "position:stuck@2"
    import pyarrow.parquet as pq

    names = pq.ParquetFile(path).schema_arrow.names
    # (x and y: the drone holds its altitude, so the held z reads what the true one does)
    assert [c for c in names if c.startswith("obs_true")] == ["obs_true_09", "obs_true_10"]
    # a fault that changed nothing (the small env's wind is uniform: a stuck wind reads the
    # same) keeps no column, and the true observation reads back as the one seen
    same = rollout(flier, "small", dataclasses.replace(cfg, faults=("wind:stuck@2",)))
    back = read_traces(write_traces(tmp_path / "same.parquet", same))
    assert back.meta.schema_version == TRUE_OBS_SCHEMA_VERSION
    np.testing.assert_array_equal(back.obs_true, back.obs)


def test_a_fault_of_an_unknown_target_is_refused_before_flying(policy) -> None:
    with pytest.raises(GatetraceError, match="target 'gps'"):
        rollout(policy, "small", RolloutConfig(trajectories=1, faults=("gps:stuck@1",)))
    with pytest.raises(GatetraceError, match="kind 'x' is not one of"):
        RolloutConfig(faults=("wind:x@1",))
    with pytest.raises(GatetraceError, match="faults must be a list of faults"):
        RolloutConfig(faults=5)
    with pytest.raises(GatetraceError, match="a fault must be an object, got 5"):
        RolloutConfig(faults=[5])


# --- the monitor -------------------------------------------------------------------------


def _slow_rolling(x: np.ndarray, y: np.ndarray, w: int) -> np.ndarray:
    out = np.full(x.size, np.nan)
    for t in range(w - 1, x.size):
        rho, _ = spearman(x[t - w + 1 : t + 1], y[t - w + 1 : t + 1])
        out[t] = np.nan if isinstance(rho, Undefined) else rho
    return out


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), w=st.integers(3, 12), levels=st.integers(2, 6))
def test_the_rolling_spearman_equals_a_window_by_window_reference(seed, w, levels) -> None:
    rng = np.random.default_rng(seed)
    x = rng.integers(0, levels, 60).astype(float)  # (ties and constant windows)
    y = rng.normal(size=60)
    y[20:30] = 1.0
    np.testing.assert_allclose(rolling_spearman(x, y, w), _slow_rolling(x, y, w), atol=1e-12)


def test_the_rolling_statistics_never_look_ahead() -> None:
    rng = np.random.default_rng(1)
    shares = rng.uniform(0.1, 0.2, (200, 7))
    obs = rng.uniform(-1, 1, (200, 16))
    reward = rng.normal(0.5, 0.1, 200)
    full = monitor_trajectory(shares, obs, reward, G, DT, fault_start_s=30.0)
    cut = 120
    future = (shares.copy(), obs.copy(), reward.copy())
    for a in future:
        a[cut:] = rng.permutation(a[cut:])  # another future
    other = monitor_trajectory(*future, G, DT, fault_start_s=30.0)
    for name in G.names:
        a, b = full.groups[name], other.groups[name]
        for key in ("rho", "rho_cusum", "share_cusum"):
            np.testing.assert_array_equal(getattr(a, key)[:cut], getattr(b, key)[:cut])
    np.testing.assert_array_equal(full.reward_rolling[:cut], other.reward_rolling[:cut])


def test_cusum_is_the_recursion() -> None:
    z = np.random.default_rng(2).normal(0.2, 1.0, 300)
    z[40] = np.nan
    up, down = cusum(z, 0.5)
    s_up = s_down = 0.0
    for t, v in enumerate(np.nan_to_num(z, nan=0.0)):
        s_up = max(0.0, s_up + (v - 0.5 if np.isfinite(z[t]) else 0.0))
        s_down = max(0.0, s_down + (-v - 0.5 if np.isfinite(z[t]) else 0.0))
        assert up[t] == pytest.approx(s_up) and down[t] == pytest.approx(s_down)


def test_the_restarted_cusum_is_the_recursion_reset_at_each_alarm() -> None:
    z = np.random.default_rng(5).normal(0.8, 1.0, 300)
    stat, alarms = cusum_alarms(z, 0.5, 4.0)
    s_up = s_down = 0.0
    want = []
    for t, v in enumerate(z):
        s_up, s_down = max(0.0, s_up + v - 0.5), max(0.0, s_down - v - 0.5)
        assert stat[t] == pytest.approx(max(s_up, s_down))
        if max(s_up, s_down) > 4.0:
            want.append(t)
            s_up = s_down = 0.0
    assert alarms.tolist() == want and len(want) > 5
    up, down = cusum(z, 0.5)
    np.testing.assert_allclose(stat[: want[0] + 1], np.maximum(up, down)[: want[0] + 1])


def test_an_alarm_before_the_fault_is_no_detection_of_it() -> None:
    # a bump of the share (steps 60 … 69) well before the fault (50 s, step 100): the detector
    # fires and is reset; without the reset its statistic would still be above h at the fault's
    # start and count as a detection at once
    rng = np.random.default_rng(6)
    shares = rng.normal(0.15, 0.01, (200, 7))
    shares[60:70, 0] += 0.05
    obs = rng.uniform(-1, 1, (200, 16))
    m = monitor_trajectory(shares, obs, np.full(200, 0.5), G, DT, fault_start_s=50.0)
    goal = m.groups["goal"]  # (its share's detector; the rolling ρ of noise alarms on its own)
    assert (
        goal.alarms_share.size
        and (60 <= goal.alarms_share).all()
        and (goal.alarms_share < 70).all()
    )
    assert goal.share_cusum[100] > goal.h_share  # (the statistic without restarts)
    assert goal.share_restarted[100] < goal.h_share


@pytest.mark.parametrize("seed", range(5))
def test_the_detector_fires_on_a_planted_change_not_on_a_stationary_series(seed) -> None:
    rng = np.random.default_rng(seed)
    calm = rng.normal(0.0, 1.0, 400)
    why, stat, z = drift_statistic(calm, 100, k=0.5, min_sigma=0.01, name="x")
    np.testing.assert_allclose(z[100:], (calm[100:] - calm[:100].mean()) / calm[:100].std())
    assert np.isnan(z[:100]).all() and (stat[:100] == 0).all()
    # (iid noise, μ and σ from 100 samples: at h = 10 none of 20 seeds fired, the largest
    # statistic was 9.2; at h = 8, 4 of 20 did)
    assert why is None and stat.max() < 10.0
    shifted = calm.copy()
    shifted[200:] += 2.0  # a shift of 2σ: about 10 / (2 − k) steps to cross h
    _, stat, _ = drift_statistic(shifted, 100, k=0.5, min_sigma=0.01, name="x")
    first = int(np.argmax(stat > 10.0))
    assert stat.max() > 10.0 and 200 <= first <= 220
    const = np.full(100, 0.3)
    why, _, _ = drift_statistic(np.full(100, np.nan), 40, k=0.5, min_sigma=0.01, name="the ρ")
    assert isinstance(why, Undefined) and "undefined on every step" in why.reason
    why, _, _ = drift_statistic(const, 40, k=0.5, min_sigma=0.0, name="the share")
    assert isinstance(why, Undefined) and "constant" in why.reason


def test_the_reward_drop_is_a_fall_below_the_pre_fault_level_or_a_failure() -> None:
    r = np.full(100, 0.5)
    r[70:] = -0.2
    drop, roll = reward_drop(r, 40, 10, 1.0, "success")
    np.testing.assert_allclose(roll, rolling_mean(r, 10))
    assert drop == float(np.argmax(roll < 0.0))  # (the rolling mean falls below 0 at 77)
    assert reward_drop(np.full(100, 0.5), 40, 10, 1.0, "collision")[0] == 99.0
    assert reward_drop(np.full(100, 0.5), 40, 10, 1.0, "success")[0] is None
    assert isinstance(reward_drop(r, 0, 10, 1.0, "success")[0], Undefined)
    assert "ends before" in reward_drop(r[:30], 40, 10, 1.0, "success")[0].reason


def test_a_nan_reward_leaves_only_its_own_windows_without_a_mean() -> None:
    """One NaN reward made every later rolling mean NaN (the running sum kept it), so a clear
    drop after it was reported as no drop at all. Now only the windows holding it have no
    mean; a drop before it stands, and none found before it is undefined, with the step."""
    r = np.full(60, 0.5)
    r[12] = np.nan
    roll = rolling_mean(r, 3)
    assert np.isnan(roll[12:15]).all() and np.allclose(np.delete(roll, [12, 13, 14]), 0.5)
    r[30:] = -2.0  # a drop the rolling mean sees at step 30, well after the NaN
    np.testing.assert_allclose(rolling_mean(r, 3)[32:], -2.0)
    why = reward_drop(r, 10, 3, 1.0, "success")[0]
    assert isinstance(why, Undefined) and "NaN or infinite at step 12" in why.reason
    assert "pre-fault reward holds NaN" in reward_drop(r, 20, 3, 1.0, "success")[0].reason
    late = r.copy()
    late[12], late[45] = 0.5, np.inf
    assert reward_drop(late, 10, 3, 1.0, "success")[0] == 30.0  # (a drop before it stands)


def test_a_constant_observation_is_named_not_a_number() -> None:
    rng = np.random.default_rng(3)
    shares = rng.uniform(0.1, 0.2, (120, 7))
    obs = rng.uniform(-1, 1, (120, 16))
    obs[:, 13:15] = 0.5  # the preference: constant in an episode
    m = monitor_trajectory(shares, obs, np.full(120, 0.5), G, DT, fault_start_s=30.0)
    pen = m.groups["penalty"]
    assert np.isnan(pen.rho).all() and "penalty" in pen.undefined_rho.reason
    assert pen.undefined_share is None  # (its share still moves)
    obs[60:, 6:9] = obs[60, 6:9]  # a stuck wind: the rolling ρ turns undefined 20 steps on
    m = monitor_trajectory(shares, obs, np.full(120, 0.5), G, DT, fault_start_s=30.0)
    assert m.groups["wind"].undefined_from(60, 40) == 79.0
    with pytest.raises(GatetraceError, match=r"window .* whole number of at least 3 steps"):
        monitor_trajectory(
            shares, obs, np.zeros(120), G, DT, fault_start_s=30, config=MonitorConfig(window_s=0.75)
        )
    with pytest.raises(GatetraceError, match="cusum_h must be > 0"):
        MonitorConfig(cusum_h=0)


def test_thresholds_are_the_largest_clean_statistic() -> None:
    rng = np.random.default_rng(4)
    mons = [
        monitor_trajectory(
            rng.uniform(0.1, 0.2, (100, 7)),
            rng.uniform(-1, 1, (100, 16)),
            np.full(100, 0.5),
            G,
            DT,
            fault_start_s=30.0,
        )
        for _ in range(3)
    ]
    h = calibrate_thresholds(mons)
    want = max(m.groups["wind"].share_cusum.max() for m in mons)
    assert h["wind"][1] == pytest.approx(max(want, 1.0))
    again = [
        monitor_trajectory(
            rng.uniform(0.1, 0.2, (100, 7)),
            rng.uniform(-1, 1, (100, 16)),
            np.full(100, 0.5),
            G,
            DT,
            fault_start_s=30.0,
            thresholds=h,
        )
    ]
    assert again[0].groups["wind"].h_share == h["wind"][1]


def test_a_detector_that_cannot_run_has_an_undefined_threshold_not_1() -> None:
    # (it was the floor, 1, which a reader takes for a real threshold)
    rng = np.random.default_rng(7)

    def flight(t: int) -> object:
        obs = rng.uniform(-1, 1, (t, 16))
        obs[:, 13:15] = 0.5  # the preference: constant in an episode, its ρ never defined
        return monitor_trajectory(rng.uniform(0.1, 0.2, (t, 7)), obs, np.full(t, 0.5), G, DT,
                                  fault_start_s=30.0)  # fmt: skip

    h = calibrate_thresholds([flight(100), flight(100)])
    assert isinstance(h["penalty"][0], Undefined)
    assert "'penalty' is undefined on every step of the reference period" in h["penalty"][0].reason
    assert "every calibration flight (2 calibration flights)" in h["penalty"][0].reason
    assert isinstance(h["penalty"][1], float) and h["penalty"][1] >= 1.0  # (its share moves)
    assert all(isinstance(v, float) for g in G.names if g != "penalty" for v in h[g])
    # flights that end within the reference period: no detector has a step to calibrate on
    short = calibrate_thresholds([flight(30), flight(40)])
    assert all(isinstance(v, Undefined) for v in short["wind"])
    assert "defined on no step after the reference period" in short["wind"][0].reason
    assert "the longest has 40 steps" in short["wind"][1].reason
    # a detector without a threshold raises no alarm, and says why, on any flight
    rng2 = np.random.default_rng(8)
    shares = rng2.uniform(0.1, 0.2, (200, 7))
    shares[120:, 2] += 0.5  # a jump that any real threshold would see
    m = monitor_trajectory(shares, rng2.uniform(-1, 1, (200, 16)), np.full(200, 0.5), G, DT,
                           fault_start_s=30.0, thresholds=short)  # fmt: skip
    wind = m.groups["wind"]
    assert wind.alarms_share.size == 0 and wind.alarms_rho.size == 0
    assert wind.undefined_share == short["wind"][1] and wind.alarm == short["wind"][0]
    assert wind.share_restarted.max() > 10.0  # (its statistic is still there, not restarted)
    got = monitor_trajectory(shares, rng2.uniform(-1, 1, (200, 16)), np.full(200, 0.5), G, DT,
                             fault_start_s=30.0, thresholds={"wind": (8.0, 8.0)})  # fmt: skip
    assert got.groups["wind"].alarms_share.size  # (the same jump, a threshold: an alarm)


def test_the_figure_draws_a_detector_without_a_threshold_as_such(tmp_path, monkeypatch) -> None:
    # (it divided the statistic by the threshold, which is no number then)
    from gatetrace.commands.monitor import _figure
    from gatetrace.trace.synthetic import synthetic_traces

    clean = synthetic_traces(2, 100, seed=1, steps_per_second=2)
    none = Undefined("no threshold: a test")
    h = {g: (8.0, 8.0) for g in G.names} | {"wind": (none, 8.0)}
    cfg = MonitorConfig()
    res = compare_traces(clean, clean, 30.0, ["wind"], cfg, h)
    assert res["monitors"][0][0].groups["wind"].undefined_rho == none
    import matplotlib.figure

    labels = []
    save = matplotlib.figure.Figure.savefig

    def saved(fig, *args, **kwargs):
        labels.extend(t.get_text() for t in fig.axes[3].get_legend().get_texts())
        return save(fig, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", saved)
    _figure(tmp_path / "f.png", clean, clean, parse_fault("wind:stuck@30"), "wind", 0,
            res["monitors"], cfg)  # fmt: skip
    assert (tmp_path / "f.png").stat().st_size > 0
    assert labels == ["CUSUM of ρ: no threshold (undefined)", "CUSUM of the share / h"]
    # a fixed h for a detector that did not run (a frozen channel's reference): not drawn as
    # a statistic of 0 under its h (it was), but as a detector that did not run
    frozen = synthetic_traces(2, 100, seed=1, steps_per_second=2)
    cols = G.groups[G.names.index("wind")].slice
    frozen.obs[:, cols] = 0.25
    res = compare_traces(frozen, frozen, 30.0, ["wind"], cfg)
    assert res["monitors"][0][0].groups["wind"].undefined_rho is not None
    labels.clear()
    _figure(tmp_path / "g.png", frozen, frozen, parse_fault("wind:stuck@30"), "wind", 0,
            res["monitors"], cfg)  # fmt: skip
    assert labels[0] == "CUSUM of ρ: did not run (undefined)"


def test_compare_traces_counts_detections_after_the_fault(policy) -> None:
    from gatetrace.trace.synthetic import synthetic_traces

    clean = synthetic_traces(4, 200, seed=1, steps_per_second=2)
    faulty = dataclasses.replace(clean, shares=clean.shares.copy())
    for sl in faulty.slices().values():
        faulty.shares[sl][100:, 2] *= 0.5  # the wind's share halves at 50 s
    res = compare_traces(clean, faulty, 50.0, ["wind"], MonitorConfig(cusum_h=8.0))
    wind = res["summary"]["wind"]
    assert wind["detection_rate"] == 1.0 and wind["reached"] == 4 and wind["targeted"]
    assert 0.0 <= wind["median_delay_s"] < 10.0
    # (every clean flight reaches the start here, so the rate after it is of the same flights)
    assert wind["clean_alarm_after_start_rate"] <= wind["false_alarm_rate"]


def test_compare_traces_refuses_flights_of_another_policy_or_seeds() -> None:
    """Clean and faulty flights of other groups, variants, models or seeds compare nothing:
    one error naming what differs (other groups were a ValueError about the shares' shape,
    another variant was scored without a word)."""
    from gatetrace.trace.synthetic import synthetic_traces

    clean = synthetic_traces(2, 100, seed=1, steps_per_second=2)
    three = GroupSpec.from_dict({"goal": [0, 3], "wind": [3, 9], "distance": [9, 16]})
    cases = {
        "observation groups": synthetic_traces(
            2, 100, seed=1, steps_per_second=2, groups=three, lags={}
        ),
        "variants": dataclasses.replace(
            clean, meta=dataclasses.replace(clean.meta, variant="constrained")
        ),
        "seeds": dataclasses.replace(clean, meta=dataclasses.replace(clean.meta, seed=7)),
    }
    for what, faulty in cases.items():
        with pytest.raises(GatetraceError, match=f"one policy from the same seeds; their {what}"):
            compare_traces(clean, faulty, 30.0, ["wind"], MonitorConfig())
    a = dataclasses.replace(clean, meta=dataclasses.replace(clean.meta, model_sha256="a" * 64))
    b = dataclasses.replace(clean, meta=dataclasses.replace(clean.meta, model_sha256="b" * 64))
    with pytest.raises(GatetraceError, match=r"model checksums differ \(aaaaaaaaaaaa… and b"):
        compare_traces(a, b, 30.0, ["wind"], MonitorConfig())
    # a checksum or seed that one of them does not record is not compared
    unknown = dataclasses.replace(clean, meta=dataclasses.replace(clean.meta, seed=None))
    assert compare_traces(a, unknown, 30.0, ["wind"], MonitorConfig())["summary"]["wind"]
    # rows out of order (step-major) mixed the trajectories of each monitored flight
    from test_analysis_protocol import _rows

    step_major = _rows(clean, np.lexsort((clean.trajectory, clean.step)))
    with pytest.raises(GatetraceError, match="the faulty traces: rows are not sorted"):
        compare_traces(clean, step_major, 30.0, ["wind"], MonitorConfig())


def test_the_monitor_counts_the_fault_from_the_step_it_acts_on() -> None:
    from gatetrace.trace.synthetic import synthetic_traces

    # 61 steps (0 … 60, step 60 at 30 s); 30.00000000075 s: the injector's rounding (1e-9 s)
    # took step 60, the monitor's (1e-9 steps) step 61, past the flight
    clean = synthetic_traces(2, 61, seed=1, steps_per_second=2)
    x = _obs(61)
    for start in (29.9999999999, 30.0, 30.00000000075, 30.1):
        y = inject_faults(x, [f"obs_15:offset@{start!r},bias=1"], G, DT)
        acted = np.flatnonzero((y != x).any(axis=1))
        res = compare_traces(clean, clean, start, ["distance"], MonitorConfig(cusum_h=8.0))
        assert res["summary"]["distance"]["reached"] == (2 if acted.size else 0), start
        assert acted.tolist() == ([60] if acted.size else [])


# --- the commands ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def model(policy, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("model") / "model.safetensors"
    save_model(path, policy)
    return path


def test_rollout_with_a_bad_fault_is_one_line_and_writes_nothing(model, tmp_path, capsys) -> None:
    out = tmp_path / "t.parquet"
    code = main(
        ["rollout", str(model), "--out", str(out), "--env", "small", "--fault", "wind:stuck"]
    )
    assert code == 2 and not out.exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the start time is missing" in err[0]


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--fault", "wind:stuck@99999"], "starts at 99999 s, after a flight's end"),
        (["--fault", "wind:stuck@0.5", "--fault", "distance:noisy@6,std=0.2", "--max-steps", "3"],
         "'distance:noisy@6,std=0.2' starts at 6 s, after a flight's end (at most 3 steps"),
    ],
)  # fmt: skip
def test_rollout_refuses_a_fault_that_starts_after_the_flight(
    model, tmp_path, capsys, extra, needle
):
    # (it flew and wrote a file of a fault that never acted)
    out = tmp_path / "t.parquet"
    code = main(["rollout", str(model), "--out", str(out), "--env", "small", *extra])
    assert code == 2 and list(tmp_path.iterdir()) == []
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and "never act" in err[0]


def test_rollout_fault_option_records_the_faults(model, tmp_path) -> None:
    out = tmp_path / "t.parquet"
    args = [
        "rollout",
        str(model),
        "--out",
        str(out),
        "--env",
        "small",
        "--trajectories",
        "1",
        "--max-steps",
        "12",
        "--fault",
        "distance:noisy@1,std=0.2",
        "--fault",
        "wind:stuck@2",
    ]
    assert main(args) == 0
    tr = read_traces(out)
    assert [f["kind"] for f in tr.meta.config["rollout"]["faults"]] == ["noisy", "stuck"]
    assert not np.array_equal(tr.obs[:, 15], tr.obs_true[:, 15])


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--fault", "wind:stuck@1"], "inside the monitor's reference period"),
        (["--fault", "gps:stuck@30"], "target 'gps'"),
        (["--fault", "wind:stuck@30", "--window", "0.7"], "window"),
        (["--fault", "wind:stuck@30", "--window", "30"], "longer than its reference period"),
        (["--fault", "wind:stuck@30", "--example", "9"], "--example must be a trajectory 0 … 1"),
        (["--fault", "wind:stuck@30", "--margin", "0"], "--margin must be a number > 0"),
        (["--fault", "wind:stuck@30", "--margin", "2", "--threshold", "8"], "give one of the two"),
        (["--fault", "wind:stuck@30", "--seed", "-3"], "the seed must be an integer ≥ 0"),
        (["--fault", "wind:stuck@99999"], "after a flight's end"),
        (["--fault", "wind:stuck@30", "--threads", "0"], "threads must be in [1, 1024], got 0"),
        (["--fault", "wind:stuck@30", "--threads", "1025"], "threads must be in [1, 1024]"),
        (
            ["--fault", "wind:stuck@30", "--fault", "wind:stuck@30.0"],
            "'wind:stuck@30' is given twice",
        ),
    ],
)
def test_monitor_errors_are_one_line_and_write_nothing(model, tmp_path, capsys, extra, needle):
    out = tmp_path / "mon"
    args = ["monitor", str(model), "--out", str(out), "--env", "small", "--trajectories", "2"]
    assert main([*args, *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]
    assert list(tmp_path.iterdir()) == []


def test_monitor_refuses_a_folder_that_is_not_its_own(model, tmp_path, capsys) -> None:
    (tmp_path / "mon").mkdir()
    (tmp_path / "mon" / "notes.txt").write_text("mine")
    args = ["monitor", str(model), "--out", str(tmp_path / "mon"), "--fault", "wind:stuck@30"]
    assert main(args) == 2
    assert "is not an earlier monitor folder" in capsys.readouterr().err
    assert (tmp_path / "mon" / "notes.txt").read_text() == "mine"


def test_monitor_writes_its_results(model, tmp_path, capsys) -> None:
    out = tmp_path / "mon"
    args = [
        "monitor",
        str(model),
        "--out",
        str(out),
        "--env",
        "small",
        "--trajectories",
        "2",
        "--window",
        "2",
        "--reference",
        "2",
        "--fault",
        "wind:stuck@3",
        "--fault",
        "distance:noisy@3,std=0.3",
    ]
    assert main(args) == 0
    data = json.loads((out / "monitor.json").read_text())
    assert [r["fault"]["spec"] for r in data["results"]] == [
        "wind:stuck@3",
        "distance:noisy@3,std=0.3",
    ]
    assert set(data["thresholds"]) == set(G.names)
    # the penalty's ρ (the preference, constant in an episode) has no threshold, and says why
    h_pen = data["thresholds"]["penalty"][0]
    assert set(h_pen) == {"undefined"} and "every calibration flight" in h_pen["undefined"]
    assert isinstance(data["thresholds"]["wind"][1], float)
    assert all(r["thresholds"] == data["thresholds"] for r in data["results"])  # (calibrated)
    # calibrated: the margin used is recorded, the config's single h is not (it is not used)
    assert data["config"]["margin"] == 1.0 and data["config"]["cusum_h"] is None
    rows = (out / "monitor.csv").read_text().splitlines()
    assert rows[0].startswith("fault,group,targeted,trajectories,reached,false_alarm_rate")
    assert rows[0].endswith(",h_rho,h_share,note")
    pen = next(r for r in rows if r.startswith("wind:stuck@3,penalty,"))
    assert ",undefined," in pen and "h_rho: no threshold:" in pen
    printed = capsys.readouterr().out  # (results, on stdout: they went to stderr)
    assert "calibrated thresholds h" in printed
    assert "penalty, ρ: no threshold: the rolling ρ of 'penalty'" in printed
    assert len(rows) == 1 + 2 * (len(G) + 1)
    for name in (
        "fault0.png",
        "fault1.png",
        "clean.parquet",
        "calibration.parquet",
        "trajectories.csv",
    ):
        assert (out / name).is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # (no temporary left)
    first = (out / "monitor.json").read_text()
    assert main(args) == 0  # an earlier monitor folder is replaced, by the same results
    assert (out / "monitor.json").read_text() == first
    # one fixed threshold: no calibration, no margin, the h given recorded
    fixed = tmp_path / "fixed"
    argv = [*args[:3], str(fixed), *args[4:], "--threshold", "8"]
    assert main(argv) == 0
    data = json.loads((fixed / "monitor.json").read_text())
    assert data["thresholds"] is None and data["config"]["calibration_seed"] is None
    assert data["config"]["margin"] is None and data["config"]["cusum_h"] == 8.0
    # … and per fault the h each detector ran with: 8, or undefined with the reason (monitor.json
    # said only "thresholds": null, the CSV alone named the detectors that did not run)
    ran = data["results"][0]["thresholds"]
    assert set(ran) == set(G.names)
    assert "the detector did not run: the rolling ρ of 'penalty'" in ran["penalty"][0]["undefined"]
    with open(fixed / "monitor.csv", newline="") as f:
        csv_h = {r["group"]: (r["h_rho"], r["h_share"]) for r in csv.DictReader(f)
                 if r["fault"] == "wind:stuck@3"}  # fmt: skip
    for g in G.names:
        got = tuple("undefined" if isinstance(v, dict) else f"{v:g}" for v in ran[g])
        assert got == tuple("undefined" if v == "undefined" else f"{float(v):g}" for v in csv_h[g])
    # the h columns: the h given where a detector ran, undefined with the reason where it could
    # not (the penalty's ρ: the preference is constant; it showed 8 there)
    with open(fixed / "monitor.csv", newline="") as f:
        table = {(r["fault"], r["group"]): r for r in csv.DictReader(f)}
    pen, wind = table["wind:stuck@3", "penalty"], table["wind:stuck@3", "wind"]
    assert pen["h_rho"] == "undefined"  # (these flights end within 4 steps: all undefined)
    assert "h_rho: the detector did not run: the rolling ρ of 'penalty'" in pen["note"]
    assert "on every clean and faulty flight (4 clean and faulty flights)" in pen["note"]
    assert "h_share: the detector did not run:" in wind["note"]
    assert table["wind:stuck@3", "any"]["h_rho"] == ""


def test_monitor_shows_progress_on_a_terminal_and_writes_the_same_results(
    model, tmp_path, capsys, monkeypatch
) -> None:
    args = ["monitor", str(model), "--env", "small", "--trajectories", "1", "--window", "2",
            "--reference", "2", "--threshold", "8", "--fault", "wind:stuck@3",
            "--threads", "2"]  # fmt: skip
    monkeypatch.setenv("TTY_COMPATIBLE", "1")  # (stderr taken for a terminal)
    # (the count is set as rollout's is; the process's own is left as it is, and 2 threads on
    # a busy machine are slow)
    counts: list[int] = []
    monkeypatch.setattr("gatetrace._threads.set_compute_threads", counts.append)
    for name, flags in (("bar", []), ("off", ["--no-progress"])):
        assert main([*args, *flags, "--out", str(tmp_path / name)]) == 0
        out = capsys.readouterr()
        assert out.out.strip().endswith(f"wrote {tmp_path / name}/monitor.json, monitor.csv, "
                                        "trajectories.csv and figures")  # fmt: skip
        shown = "flying 1 clean trajectories" in out.err and "1/1 trajectories ended" in out.err
        # (each bar named by its set: they all read "rollout")
        assert ("fault0" in out.err and "rollout" not in out.err) == (name == "bar"), out.err
        assert shown == (name == "bar") and (out.err == "") == (name == "off"), out.err
        assert "rollout" not in out.out and "step " not in out.out
        assert out.out.startswith("wind:stuck@3: any group — false alarms ")  # (results)
    assert counts == [2, 2]
    # the display sees the flights and changes nothing in what is written
    written = sorted(p.name for p in (tmp_path / "bar").iterdir())
    assert written == sorted(p.name for p in (tmp_path / "off").iterdir())
    assert {"clean.parquet", "fault0.parquet", "monitor.json", "fault0.png"} <= set(written)
    for name in written:
        same = (tmp_path / "bar" / name).read_bytes() == (tmp_path / "off" / name).read_bytes()
        assert same, name


def test_a_fixed_threshold_is_the_h_of_the_detectors_that_ran_only() -> None:
    # (monitor --threshold wrote the h given for every detector, also one that never ran)
    from gatetrace.commands.monitor import _fixed_thresholds

    rng = np.random.default_rng(7)

    def flight(t: int) -> object:
        obs = rng.uniform(-1, 1, (t, 16))
        obs[:, 13:15] = 0.5  # the preference: constant in an episode, its ρ never defined
        shares = rng.uniform(0.1, 0.2, (t, 7))
        return monitor_trajectory(shares, obs, np.full(t, 0.5), G, DT, fault_start_s=30.0,
                                  config=MonitorConfig(cusum_h=5.0))  # fmt: skip

    hs = _fixed_thresholds({"monitors": ([flight(100)], [flight(90)])}, 5.0)
    assert set(hs) == set(G.names)
    pen = hs["penalty"][0]
    assert isinstance(pen, Undefined) and pen.reason.startswith("the detector did not run: ")
    assert "on every clean and faulty flight (2 clean and faulty flights)" in pen.reason
    assert hs["penalty"][1] == 5.0
    assert all(v == 5.0 for g in G.names if g != "penalty" for v in hs[g])
    # flights within the reference period: no detector ran, none shows an h
    short = _fixed_thresholds({"monitors": ([flight(30)], [flight(40)])}, 5.0)
    assert all(isinstance(v, Undefined) for g in G.names for v in short[g])
    assert "defined on no step after the reference period" in short["wind"][0].reason


def test_the_line_said_of_an_experiment_without_alarms_reads_undefined_not_undefined_s():
    """With no alarm after the fault's start the median delay is undefined, and the line said
    of the experiment read "median delay undefined s"."""
    from gatetrace.commands.monitor import _summary_line

    none = Undefined("no trajectory raised an alarm after the fault's start")
    line = {"false_alarm_rate": 0.0, "detection_rate": 0.0, "median_delay_s": none,
            "alarm_before_drop_rate": Undefined("no reward dropped")}  # fmt: skip
    said = _summary_line("wind:stuck@30", line)
    assert said == (
        "wind:stuck@30: any group — false alarms 0%, detections 0%, median delay undefined, "
        "alarm before the reward drop undefined"
    )
    line.update(detection_rate=0.5, median_delay_s=2.25)
    assert "detections 50%, median delay 2.2 s," in _summary_line("wind:stuck@30", line)


def test_an_undefined_reward_drop_is_left_out_of_the_drop_rates() -> None:
    """A trajectory whose reward drop is undefined (a NaN reward after the fault's start,
    before any drop) was counted as one without a drop: the rate's denominator held it."""
    from gatetrace.trace.synthetic import synthetic_traces

    clean = synthetic_traces(4, 200, seed=1, steps_per_second=2)
    clean.reward[:] = 0.5  # (a level reward: no drop anywhere)
    faulty = dataclasses.replace(clean, reward=clean.reward.copy())
    sl = faulty.slices()
    faulty.reward[sl[0]][120] = np.nan  # undefined: a NaN reward before any drop
    faulty.reward[sl[1]][130:] = -2.0  # a drop
    clean.reward[list(sl.values())[2]][150] = np.inf  # a clean flight's drop undefined
    res = compare_traces(clean, faulty, 50.0, ["wind"], MonitorConfig(cusum_h=8.0))
    wind = res["summary"]["wind"]
    assert wind["reached"] == 4
    assert wind["reward_drop_rate"] == pytest.approx(1 / 3)  # (1 of the 3 defined; was 1/4)
    assert wind["clean_reward_drop_rate"] == 0.0  # (0 of 3)
    faulty.reward[:] = np.nan  # every faulty drop undefined: the rate has nothing to count
    for s in sl.values():
        faulty.reward[s][:100] = 0.5  # (a finite pre-fault level)
    none = compare_traces(clean, faulty, 50.0, ["wind"], MonitorConfig(cusum_h=8.0))
    rate = none["summary"]["wind"]["reward_drop_rate"]
    assert isinstance(rate, Undefined) and "defined reward drop" in rate.reason
