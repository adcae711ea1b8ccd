"""Follow-ups of a review of the faithfulness check (gatetrace explain) and the streaming
monitor (gatetrace monitor): the replay's check of its policy argument, and the alarm rates of
groups whose detectors do not run."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from gatetrace.errors import GatetraceError
from test_rollout_followups2 import _PolicyOnADevice


def test_the_replay_takes_any_policy_that_it_can_run_and_refuses_a_path() -> None:
    """The replay asked for a torch module, so a stand-in policy that has what it uses (called,
    a config, an initial state) was refused as no policy, as rollout does not refuse it."""
    from gatetrace.explain.replay import replay
    from gatetrace.trace.synthetic import flown_by, synthetic_traces

    policy = _PolicyOnADevice()
    tr = flown_by(policy, synthetic_traces(2, [5, 4], seed=0))
    rep = replay(policy, tr)
    assert rep.n_rows == 9 and rep.max_prob_error <= 1e-6

    class NotCallable:
        config = policy.config

        def initial_state(self, n: int) -> Any:
            return policy.initial_state(n)

    for bad in ("runs/quick/train/constrained", None, NotCallable()):
        with pytest.raises(GatetraceError, match=r"^the policy must be a GroupGatedPolicy \("):
            replay(bad, tr)


def test_a_group_whose_detectors_do_not_run_has_undefined_alarm_rates_not_0() -> None:
    """A group whose two detectors had no threshold (calibration flights that end within the
    reference period) raised no alarm on any flight, and its rates read 0 % false alarms and
    0 % detections, the figures of a monitor that watched and missed the fault."""
    import dataclasses

    from gatetrace.analysis.monitor import (
        MonitorConfig,
        calibrate_thresholds,
        compare_traces,
        monitor_trajectory,
    )
    from gatetrace.analysis.undefined import Undefined
    from gatetrace.trace.synthetic import synthetic_traces

    cal = synthetic_traces(2, [30, 36], seed=3, steps_per_second=2)  # (15 and 18 s: < 20 s)
    g, dt = cal.meta.groups, float(cal.meta.dt_s)
    mons = [
        monitor_trajectory(cal.shares[s], cal.obs[s], cal.reward[s], g, dt, fault_start_s=20.0)
        for s in cal.slices().values()
    ]
    h = calibrate_thresholds(mons)
    assert all(isinstance(v, Undefined) for v in h["wind"])
    clean = synthetic_traces(3, 200, seed=1, steps_per_second=2)
    faulty = dataclasses.replace(clean, shares=clean.shares.copy())
    for sl in faulty.slices().values():
        faulty.shares[sl][100:, 2] *= 0.5  # (the wind's share halves at 50 s)
    res = compare_traces(clean, faulty, 50.0, ["wind"], MonitorConfig(), {**h, "goal": (8.0, 8.0)})
    wind = res["summary"]["wind"]
    for key in (
        "false_alarm_rate",
        "clean_alarm_after_start_rate",
        "detection_rate",
        "median_delay_s",
        "alarm_before_drop_rate",
    ):
        assert isinstance(wind[key], Undefined), (key, wind[key])  # (0.0, but for the delay)
    assert "has a detector of the group running" in wind["detection_rate"].reason
    rows = [r for r in res["trajectories"] if r["group"] == "wind"]
    assert all(isinstance(r["detection_s"], Undefined) for r in rows)
    assert "no detector of 'wind' runs on this flight" in rows[0]["clean_alarm_s"].reason
    # a group with a threshold is counted as before, and so is "any" through it
    assert isinstance(res["summary"]["goal"]["false_alarm_rate"], float)
    assert isinstance(res["summary"]["any"]["detection_rate"], float)
    assert res["summary"]["wind"]["rho_undefined_rate"] == 0.0  # (no detector's: still counted)


def test_a_clean_flight_that_ends_within_the_reference_is_no_flight_without_a_false_alarm():
    """False alarms are counted after the reference period; a clean flight that ended within
    it cannot raise one, and was counted as a flight that raised none (here 1 of 2, not 1 of 1)."""
    import dataclasses

    from gatetrace.analysis.monitor import MonitorConfig, compare_traces
    from gatetrace.analysis.undefined import Undefined
    from gatetrace.trace.synthetic import synthetic_traces

    clean = synthetic_traces(2, [200, 30], seed=1, steps_per_second=2)  # (the 2nd ends at 15 s)
    sl = clean.slices()[0]
    clean.shares[sl.start + 60 : sl.stop, 2] *= 0.5  # (a clean drift of the wind's share at 30 s)
    faulty = dataclasses.replace(clean, shares=clean.shares.copy())
    res = compare_traces(clean, faulty, 50.0, ["wind"], MonitorConfig(cusum_h=8.0))
    wind = res["summary"]["wind"]
    assert wind["false_alarm_rate"] == 1.0  # (it read 0.5)
    short = next(r for r in res["trajectories"] if r["group"] == "wind" and r["trajectory"] == 1)
    assert isinstance(short["clean_alarm_s"], Undefined)
    assert "the flight has 30 steps" in short["clean_alarm_s"].reason
    assert wind["reached"] == 1 and wind["detection_rate"] == 1.0
    flat = dataclasses.replace(clean, shares=np.full_like(clean.shares, 1 / 7))
    none = compare_traces(flat, flat, 50.0, ["wind"], MonitorConfig(cusum_h=8.0))
    assert none["summary"]["wind"]["false_alarm_rate"] == 0.0  # (watched, without an alarm)


def test_monitor_refuses_a_fault_that_holds_no_step_before_flying(tmp_path: Any, capsys) -> None:
    from gatetrace.cli import main
    from gatetrace.policy import GroupGatedPolicy, policy_preset
    from gatetrace.train.checkpoint import save_model

    model = tmp_path / "model.safetensors"
    save_model(model, GroupGatedPolicy(policy_preset("cpu")))
    out = tmp_path / "mon"
    args = ["monitor", str(model), "--out", str(out), "--env", "small", "--fault"]
    assert main([*args, "wind:stuck@30.1-30.4"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "acts on no step" in err[0] and not out.exists()


@pytest.mark.parametrize("targets", [["wnd"], "wind", ["wind", "gps"]])
def test_compare_traces_refuses_targets_that_are_no_group_names(targets: Any) -> None:
    """A target that names no group marked none as targeted, without a word (the summary's
    ``targeted`` said the fault hit nothing), and one text was searched as a text."""
    from gatetrace.analysis.monitor import MonitorConfig, compare_traces
    from gatetrace.trace.synthetic import synthetic_traces

    tr = synthetic_traces(2, 100, seed=1, steps_per_second=2)
    with pytest.raises(GatetraceError, match=r"^the fault's targets must be a list of the tr"):
        compare_traces(tr, tr, 30.0, targets, MonitorConfig())
    summary = compare_traces(tr, tr, 30.0, ["wind"], MonitorConfig())["summary"]
    assert [g for g, v in summary.items() if v["targeted"]] == ["wind"]


def test_a_rho_undefined_early_in_the_reference_is_no_frozen_channel_later() -> None:
    """ρ undefined at or after the fault's start counts for a group whose ρ was defined on
    every reference step from its first window on (docs/monitor.md); it was checked from the
    first defined value on, so a ρ undefined at the start of the reference (a constant
    stretch at take-off) passed, and its next constant stretch read as a frozen channel."""
    from gatetrace.analysis.monitor import monitor_trajectory
    from gatetrace.policy import policy_preset

    groups = policy_preset("cpu").groups
    rng = np.random.default_rng(3)
    t, k = 200, groups.names.index("wind")
    shares = rng.uniform(0.1, 0.2, (t, len(groups)))
    obs = rng.uniform(-1, 1, (t, groups.obs_dim))
    cols = groups.groups[k].slice
    obs[60:, cols] = obs[60, cols]  # (stuck from step 60, 30 s)
    kw = {"fault_start_s": 30.0}
    steady = monitor_trajectory(shares, obs, np.full(t, 0.5), groups, 0.5, **kw)
    assert steady.groups["wind"].undefined_from(60, 40) == 79.0  # (W = 20: from 60 + 19)
    shares[:25, k] = 0.15  # (the share constant over the first 25 steps: ρ undefined 19 … 24)
    early = monitor_trajectory(shares, obs, np.full(t, 0.5), groups, 0.5, **kw).groups["wind"]
    assert np.isnan(early.rho[19:25]).all() and np.isfinite(early.rho[25:40]).all()
    assert early.undefined_from(60, 40) is None  # (it read 79.0)


@pytest.mark.parametrize("margin", [float("nan"), 0.0, -2.0, float("inf"), "2"])
def test_calibrate_thresholds_refuses_a_margin_that_is_no_number_above_0(margin: Any) -> None:
    """A NaN margin made every threshold NaN, which no statistic exceeds (detectors that never
    alarm, without a word); 0 or less made every threshold the floor, 1."""
    from gatetrace.analysis.monitor import calibrate_thresholds, monitor_trajectory
    from gatetrace.policy import policy_preset

    groups = policy_preset("cpu").groups
    rng = np.random.default_rng(4)
    mon = monitor_trajectory(
        rng.uniform(0.1, 0.2, (100, len(groups))), rng.uniform(-1, 1, (100, groups.obs_dim)),
        np.full(100, 0.5), groups, 0.5, fault_start_s=30.0,
    )  # fmt: skip
    with pytest.raises(GatetraceError, match=r"^the calibration margin must be a number > 0"):
        calibrate_thresholds([mon], margin)
    h = calibrate_thresholds([mon], 2.0)["wind"][1]
    assert h == max(2.0 * mon.groups["wind"].share_cusum.max(), 1.0)


@pytest.mark.parametrize("h", [float("nan"), float("inf"), 0.0, -1.0, None])
def test_a_threshold_that_is_no_number_above_0_is_refused(h: Any) -> None:
    """monitor_trajectory's thresholds were taken as given: a NaN h, which no statistic
    exceeds, made a detector that never alarms, without a word."""
    from gatetrace.analysis.monitor import monitor_trajectory
    from gatetrace.policy import policy_preset

    groups = policy_preset("cpu").groups
    rng = np.random.default_rng(5)
    args = (
        rng.uniform(0.1, 0.2, (100, len(groups))), rng.uniform(-1, 1, (100, groups.obs_dim)),
        np.full(100, 0.5), groups, 0.5,
    )  # fmt: skip
    with pytest.raises(GatetraceError, match=r"^the threshold h of the share detector must be"):
        monitor_trajectory(*args, fault_start_s=30.0, thresholds={"wind": (8.0, h)})
    ok = monitor_trajectory(*args, fault_start_s=30.0, thresholds={"wind": (8.0, 8.0)})
    assert ok.groups["wind"].h_share == 8.0


@pytest.mark.parametrize("chunk_rows", [0, -3, 2.5, True, "64"])
def test_rows_per_call_that_are_no_whole_number_above_0_are_refused(chunk_rows: Any) -> None:
    """chunk_rows=0 was Python's ValueError of a range's step (the ablation and the IG)."""
    import torch

    from gatetrace.explain.ablation import baseline, group_ablation
    from gatetrace.explain.attribution import grouped_integrated_gradients
    from gatetrace.explain.replay import replay
    from gatetrace.policy import GroupGatedPolicy, policy_preset
    from gatetrace.trace.synthetic import flown_by, synthetic_traces

    torch.manual_seed(0)
    policy = GroupGatedPolicy(policy_preset("cpu"))
    tr = flown_by(policy, synthetic_traces(2, [5, 4], seed=0))
    rep = replay(policy, tr)
    base = baseline(tr.obs, "mean")
    needle = r"^chunk_rows must be a whole number ≥ 1, got "
    for mode in ("step", "sequence"):
        with pytest.raises(GatetraceError, match=needle):
            group_ablation(policy, rep, base, mode, chunk_rows=chunk_rows)
    with pytest.raises(GatetraceError, match=needle):
        grouped_integrated_gradients(policy, rep, base, chunk_rows=chunk_rows)
    assert group_ablation(policy, rep, base, "step", chunk_rows=4).tv.shape[0] == 9


def test_an_undefined_fraction_names_its_effect_as_the_tables_do() -> None:
    """The reason read "every group's mean abs_ig is 0", the table's key."""
    from gatetrace.explain.compare import group_table

    shares = np.array([[0.4, 0.3, 0.2, 0.1]])
    zero = np.zeros((1, 4))
    rows = group_table(("a", "b", "c", "d"), shares, zero, zero, zero, zero)
    assert str(rows[0]["tv_fraction"].reason) == "every group's mean ablation effect (TV) is 0"
    assert str(rows[0]["abs_ig_fraction"].reason) == "every group's mean |IG| is 0"
