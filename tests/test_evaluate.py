"""Policy evaluation: outcome counts over fresh episodes, and the Wilson interval."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from typer.testing import CliRunner

from gatetrace.cli import app
from gatetrace.errors import GatetraceError
from gatetrace.policy import GroupGatedPolicy, policy_preset
from gatetrace.trace.evaluate import evaluate_model, evaluate_policy, wilson_interval
from gatetrace.trace.rollout import RolloutConfig, rollout
from gatetrace.train.checkpoint import save_model
from gatetrace.train.pretrained import pretrained_run


@pytest.fixture(scope="module")
def policy() -> GroupGatedPolicy:
    torch.manual_seed(0)
    return GroupGatedPolicy(policy_preset("cpu"))


def test_wilson_interval_known_values() -> None:
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    with pytest.raises(GatetraceError, match="successes"):
        wilson_interval(3, 2)


@given(st.integers(1, 5000), st.data())
def test_wilson_interval_holds_the_rate_and_narrows(trials: int, data: st.DataObject) -> None:
    k = data.draw(st.integers(0, trials))
    lo, hi = wilson_interval(k, trials)
    assert 0.0 <= lo <= k / trials <= hi <= 1.0
    lo4, hi4 = wilson_interval(4 * k, 4 * trials)
    assert hi4 - lo4 < hi - lo  # four times the episodes: a narrower interval


def test_counts_match_the_rollouts_of_the_same_seeds(policy: GroupGatedPolicy) -> None:
    tr = rollout(policy, "small", RolloutConfig(trajectories=6, seed=3, wind_map=False))
    want = Counter(tr.outcomes().values())
    for batch in (6, 4, 1):  # how the episodes are batched does not change any of them
        res = evaluate_policy(policy, "small", 6, seed=3, batch=batch)
        got = {k: v for k, v in res["outcomes"].items() if v}
        assert got == dict(want)
        assert sum(res["outcomes"].values()) == 6
    sampled = [evaluate_policy(policy, "small", 5, deterministic=False, seed=1) for _ in range(2)]
    assert sampled[0] == sampled[1] and sampled[0]["actions"] == "sampled"
    # sampled actions too: an episode is the same however the episodes are batched, and the
    # same as the rollout's trajectory of that seed
    tr = rollout(
        policy, "small", RolloutConfig(trajectories=6, seed=3, deterministic=False, wind_map=False)
    )
    want = Counter(tr.outcomes().values())
    for batch in (6, 4, 1):
        res = evaluate_policy(policy, "small", 6, seed=3, batch=batch, deterministic=False)
        assert {k: v for k, v in res["outcomes"].items() if v} == dict(want), batch


def test_a_sampled_trajectory_does_not_depend_on_the_others(policy: GroupGatedPolicy) -> None:
    def fly(seed: int, n: int):
        cfg = RolloutConfig(trajectories=n, seed=seed, deterministic=False, max_steps=30)
        return rollout(policy, "small", cfg)

    three, one = fly(0, 3), fly(2, 1)
    s3, s1 = three.slices()[2], one.slices()[0]
    assert (three.action[s3] == one.action[s1]).all()
    assert (three.obs[s3] == one.obs[s1]).all()
    greedy = rollout(policy, "small", RolloutConfig(trajectories=1, seed=2, max_steps=30))
    g = greedy.action[greedy.slices()[0]]
    m = min(len(g), s1.stop - s1.start)
    assert not (g[:m] == one.action[s1][:m]).all()  # it does sample


def test_a_trained_policy_mostly_succeeds() -> None:
    res = evaluate_model(pretrained_run("unconstrained"), 24, seed=100)
    assert res["success_rate"] >= 0.6, res
    assert res["success_ci95"][0] <= res["success_rate"] <= res["success_ci95"][1]
    assert res["mean_steps_success"] > 20  # holding at the target alone takes 20 steps


def test_bad_settings_are_refused(policy: GroupGatedPolicy) -> None:
    with pytest.raises(GatetraceError, match="episodes"):
        evaluate_policy(policy, "small", 0)
    with pytest.raises(GatetraceError, match="preference"):
        evaluate_policy(policy, "small", 3, preference=1.5)
    with pytest.raises(GatetraceError, match="batch"):
        evaluate_policy(policy, "small", 3, batch=0)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"episodes": True}, "episodes must be an integer in .*, got True"),
        ({"episodes": 3, "batch": True}, "batch must be a positive integer, got True"),
        ({"episodes": 3, "preference": "0.5"}, r"ω0 must be in \[0, 1\], got '0.5'"),
        ({"episodes": 3, "deterministic": "no"}, "deterministic must be true or false"),
    ],
)
def test_settings_of_the_wrong_type_are_one_error(policy: GroupGatedPolicy, kwargs, needle) -> None:
    with pytest.raises(GatetraceError, match=needle):
        evaluate_policy(policy, "small", **kwargs)


def test_cli_writes_json_and_refuses_a_missing_model(
    policy: GroupGatedPolicy, tmp_path: Path
) -> None:
    model = tmp_path / "model.safetensors"
    save_model(model, policy)
    out = tmp_path / "eval.json"
    runner = CliRunner()
    res = runner.invoke(
        app, ["evaluate", str(model), "--episodes", "3", "--env", "small", "--json", str(out)]
    )
    assert res.exit_code == 0, res.output
    assert "over 3 episodes" in res.output
    assert json.loads(out.read_text())["episodes"] == 3
    bad = runner.invoke(app, ["evaluate", str(tmp_path / "none.safetensors"), "--json",
                              str(tmp_path / "x.json")])  # fmt: skip
    assert bad.exit_code != 0 and not (tmp_path / "x.json").exists()


def test_a_negative_seed_is_refused(policy: GroupGatedPolicy) -> None:
    with pytest.raises(GatetraceError, match="seed must be an integer ≥ 0, got -4"):
        evaluate_policy(policy, "small", 2, seed=-4)


def test_cli_refuses_bad_threads_and_output_before_flying(
    policy: GroupGatedPolicy, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from gatetrace.cli import main

    model = tmp_path / "model.safetensors"
    save_model(model, policy)
    (tmp_path / "afile").write_text("")
    base = ["evaluate", str(model), "--episodes", "2", "--env", "small"]
    assert main([*base, "--threads", "-2"]) == 2
    assert capsys.readouterr().err.strip() == "error: threads must be in [1, 1024], got -2"
    assert main([*base, "--json", str(tmp_path / "afile" / "e.json")]) == 2
    err = capsys.readouterr()
    assert "afile is a file, not a folder" in err.err and "success" not in err.out
    assert main([*base, "--json", str(tmp_path)]) == 2
    assert "it is a folder, not a file" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "model.safetensors"]


def test_cli_json_may_not_overwrite_the_model_it_reads(
    policy: GroupGatedPolicy, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from gatetrace.cli import main

    model = tmp_path / "model.safetensors"
    save_model(model, policy)
    (tmp_path / "config.json").write_text("{}")
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    for target in (model, tmp_path / "config.json"):
        args = ["evaluate", str(tmp_path), "--episodes", "2", "--env", "small"]
        assert main([*args, "--json", str(target)]) == 2
        err = capsys.readouterr()
        assert f"cannot write {target}: it is the" in err.err and "success" not in err.out
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_numpy_numbers_are_taken_as_python_numbers(policy: GroupGatedPolicy) -> None:
    # (np.int64 seeds and counts and a np.float32 preference were refused)
    import numpy as np

    res = evaluate_policy(
        policy, "small", np.int64(3), seed=np.int64(5), batch=np.int64(2),
        preference=np.float32(0.25), deterministic=np.False_,
    )  # fmt: skip
    assert res == evaluate_policy(
        policy, "small", 3, seed=5, batch=2, preference=0.25, deterministic=False
    )
    assert type(res["seed"]) is int and json.loads(json.dumps(res)) == res


@pytest.mark.parametrize("name", ["e.txt", "e", "e.json.tmp"])
def test_cli_json_of_another_suffix_is_refused_before_flying(
    policy: GroupGatedPolicy, tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str
) -> None:
    # (--json e.txt wrote the JSON result under a .txt name)
    from gatetrace.cli import main

    model = tmp_path / "model.safetensors"
    save_model(model, policy)
    base = ["evaluate", str(model), "--episodes", "2", "--env", "small"]
    assert main([*base, "--json", str(tmp_path / name)]) == 2
    err = capsys.readouterr()
    assert f"--json must name a .json file, got {name}" in err.err and "success" not in err.out
    assert main([*base, "--json", str(tmp_path / "E.JSON")]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["E.JSON", "model.safetensors"]


@pytest.mark.parametrize("earlier", ["plain", "preference"])
@pytest.mark.parametrize("stop", [OSError("disk full"), KeyboardInterrupt()])
def test_cli_json_stopped_at_its_write_leaves_the_earlier_result_whole(
    policy: GroupGatedPolicy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, earlier, stop
) -> None:
    # (the JSON was renamed in, then the preference table it replaced removed: stopped in
    # between, the new result stood beside the old table, which no later run removed)
    import os

    from gatetrace.cli import main
    from gatetrace.trace.preferences import CSV_HEADER

    model = tmp_path / "model.safetensors"
    save_model(model, policy)
    out, table = tmp_path / "e.json", tmp_path / "e.csv"
    if earlier == "plain":
        out.write_text(json.dumps({"success_rate": 0.5, "success_ci95": [0, 1], "outcomes": {}}))
    else:
        out.write_text(json.dumps({"kind": "preference_front"}))
        table.write_text(",".join(CSV_HEADER) + "\n0,1,2,0.5,0,1,1,-3,0.1\n")
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    real = os.chmod
    calls = []

    def stopped(path, mode, *a, **k):  # (atomic_path's last step before its rename)
        calls.append(path)
        raise stop

    monkeypatch.setattr(os, "chmod", stopped)
    args = ["evaluate", str(model), "--episodes", "1", "--env", "small", "--json", str(out)]
    assert main(args) == (130 if isinstance(stop, KeyboardInterrupt) else 2) and calls
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before  # (no temporaries)
    monkeypatch.setattr(os, "chmod", real)
    # stopped just after the rename: the new result, without the table it replaced
    rename = os.replace

    def renamed_then_stopped(src, dst, *a, **k):
        rename(src, dst, *a, **k)
        if Path(dst) == out:
            raise stop

    monkeypatch.setattr(os, "replace", renamed_then_stopped)
    assert main(args) != 0
    monkeypatch.setattr(os, "replace", rename)
    assert json.loads(out.read_text())["episodes"] == 1 and not table.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e.json", "model.safetensors"]
    assert main(args) == 0
    assert json.loads(out.read_text())["episodes"] == 1 and not table.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e.json", "model.safetensors"]


def test_cli_json_whose_stale_table_is_removed_meanwhile_is_written(
    policy: GroupGatedPolicy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import gatetrace.commands.analysis as commands
    from gatetrace.cli import main

    model = tmp_path / "model.safetensors"
    save_model(model, policy)
    out = tmp_path / "e.json"
    # (found stale before the flights, gone by the write: nothing to move aside)
    monkeypatch.setattr(commands, "_stale_front_csv", lambda _p: tmp_path / "e.csv")
    args = ["evaluate", str(model), "--episodes", "1", "--env", "small", "--json", str(out)]
    assert main(args) == 0
    assert json.loads(out.read_text())["episodes"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e.json", "model.safetensors"]


def test_cli_json_replaces_a_preference_result_written_during_its_flights_whole(
    policy: GroupGatedPolicy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the table to remove was looked for before the flights: a preference result that another
    # evaluation wrote meanwhile kept its table beside the new plain result
    import gatetrace.trace.evaluate as E
    from gatetrace.cli import main
    from gatetrace.trace.preferences import CSV_HEADER

    model = tmp_path / "model.safetensors"
    save_model(model, policy)
    out, table = tmp_path / "e.json", tmp_path / "e.csv"
    fly = E.evaluate_model

    def flown_meanwhile(*a, **k):  # (the other evaluation ends during this one's flights)
        res = fly(*a, **k)
        out.write_text(json.dumps({"kind": "preference_front"}))
        table.write_text(",".join(CSV_HEADER) + "\n0,1,2,0.5,0,1,1,-3,0.1\n")
        return res

    monkeypatch.setattr(E, "evaluate_model", flown_meanwhile)
    args = ["evaluate", str(model), "--episodes", "1", "--env", "small", "--json", str(out)]
    assert main(args) == 0
    assert json.loads(out.read_text())["episodes"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e.json", "model.safetensors"]


def test_two_result_sets_written_at_once_are_never_mixed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, race
) -> None:
    # two `evaluate --preferences --json` at once renamed their files in one after the other,
    # so the JSON of one could stand beside the CSV of the other
    import os

    import gatetrace.commands.analysis as commands

    targets = [tmp_path / "e.json", tmp_path / "e.csv"]
    rename = os.replace

    def slow_replace(src, dst, *a, **k):  # (the first writer pauses between its two renames)
        rename(src, dst, *a, **k)
        race.pause()

    monkeypatch.setattr(os, "replace", slow_replace)
    errors = race.run(
        lambda: commands._write_together([(t, b"first") for t in targets]),
        lambda: commands._write_together([(t, b"second") for t in targets]),
    )
    assert errors == []
    assert [p.read_bytes() for p in targets] == [b"second", b"second"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e.csv", "e.json"]


def test_a_model_is_evaluated_in_the_env_its_run_trained_it_in(
    policy: GroupGatedPolicy, tmp_path: Path, monkeypatch
) -> None:
    # (a model copied into another run's folder was evaluated in that run's env without a word)
    import gatetrace.trace.evaluate as E
    from gatetrace.train.envs import env_section

    flown = []
    monkeypatch.setattr(E, "evaluate_policy", lambda p, env, *a, **k: flown.append(env) or {})
    model = tmp_path / "model.safetensors"
    save_model(model, policy, {"run": {"env": env_section("small", dt_s=0.25)}})
    evaluate_model(model, 1)  # alone: the env it records (it was the env defaults)
    assert flown.pop()["dt_s"] == 0.25
    config = tmp_path / "config.json"
    config.write_text(json.dumps({"env": env_section("small", dt_s=0.25)}))
    evaluate_model(tmp_path, 1)  # its own run's config.json: that env
    assert flown.pop()["dt_s"] == 0.25
    config.write_text(json.dumps({"env": env_section("small")}))
    with pytest.raises(GatetraceError, match=r"env\.dt_s \(0\.25 in the model file, 0\.5 in") as e:
        evaluate_model(tmp_path, 1)
    assert str(model) in str(e.value) and str(config) in str(e.value) and not flown
    evaluate_model(tmp_path, 1, env_config="small")  # (an env named by the caller: flown)
    assert flown.pop() == "small"


@pytest.mark.parametrize(("grid", "flights"), [([], 1), (["--preferences", "2"], 2)])
def test_cli_no_progress_reports_no_flights(
    policy: GroupGatedPolicy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, grid, flights
) -> None:
    # (train, run, explain and record-demos take --no-progress; evaluate's lines on stderr,
    # every 5 s through the flights of many episodes, could not be turned off)
    from gatetrace.cli import main
    from gatetrace.commands import analysis

    model = tmp_path / "model.safetensors"
    save_model(model, policy)
    reports: list[tuple[int, int]] = []  # (each report, not only those 5 s apart)
    monkeypatch.setattr(analysis, "_progress_printer", lambda: lambda *a: reports.append(a))
    args = ["evaluate", str(model), "--episodes", "1", "--env", "small", "--seed", "0", *grid]
    assert main(args) == 0
    assert reports and reports[-1] == (flights, flights)  # (one episode at each ω0)
    reports.clear()
    assert main([*args, "--no-progress"]) == 0
    assert reports == []
