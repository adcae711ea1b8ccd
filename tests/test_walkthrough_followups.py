"""A new user's walkthrough of the docs (the own site, the own env, analysing and explaining):
each place where a command of the docs, an error or an output let the user down."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import numpy as np
import pytest

from gatetrace._io import sha256_file
from gatetrace.cli import main
from gatetrace.report import write_report
from gatetrace.trace import write_traces
from gatetrace.train.checkpoint import save_model
from test_explain import SMALL, recorded, small_policy


@pytest.fixture
def blank_figures(monkeypatch: pytest.MonkeyPatch, blank_alignment_figures: None) -> None:
    """The report's share, uplift and correlation figures written as empty files too (these
    tests read its text; the figures are drawn by the tests of figures.py); traces without
    positions (as one's own env's) leave out the map."""
    import gatetrace.report.report as report

    def blank(*args, **kw):
        path = Path(kw.get("path", args[-1]))
        path.write_bytes(b"")
        return path

    for name in ("share_figure", "uplift_figure", "correlation_figure"):
        monkeypatch.setattr(report.F, name, blank)


# ---- the report's faithfulness section names a command that makes the check ----------------


def _missing_check_command(root: Path, name: str) -> str:
    md = (root / "report" / "report.md").read_text(encoding="utf-8")
    found = re.search(
        rf"No faithfulness check of {name} in this folder \(explain/{name}/explain\.json\): "
        rf"`([^`]*)` \(run in the folder that holds {root.name}/\) makes one",
        md,
    )
    assert found, md
    return found.group(1)


def test_the_report_of_an_own_folder_names_an_explain_command_that_works(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, blank_figures: None
) -> None:
    # a folder laid out as a pipeline's by one's own script (examples/own_env.py, docs/training.md
    # "Other envs"): its run's name is no pipeline variant, so `gatetrace run --variant NAME`,
    # which the report named, is refused
    monkeypatch.chdir(tmp_path)
    root = tmp_path / "own"
    run = root / "train" / "mine"
    run.mkdir(parents=True)
    policy = small_policy(8, action_nvec=(5,))  # one axis of five choices, as MultiDiscrete([5])
    save_model(run / "model.safetensors", policy)
    tr = recorded(policy, lengths=(24, 18))
    tr.meta.action_nvec = (5,)
    tr.position[:] = np.nan  # (an env of one's own that gives no positions: no map)
    tr.meta.model_sha256 = sha256_file(run / "model.safetensors")
    write_traces(root / "traces" / "mine.parquet", tr)
    write_report(root)
    argv = shlex.split(_missing_check_command(root, "mine"))
    assert argv[0] == "gatetrace"
    monkeypatch.chdir(root.parent)  # (where the report says to run it)
    assert main(argv[1:]) == 0
    write_report(root)  # the report now shows the check that the command made
    md = (root / "report" / "report.md").read_text(encoding="utf-8")
    assert "No faithfulness check of mine" not in md
    # of this policy's 5 joint actions, not the urban drone's 27
    assert "how far the 5-action distribution moves (total variation" in md


def test_the_report_of_a_pipeline_folder_names_the_folder_in_its_command(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, blank_figures: None
) -> None:
    # without --out, the pipeline's explain stage works on runs/quick, not on this folder
    monkeypatch.chdir(tmp_path)
    root = tmp_path / "runs" / "site"
    (root / "traces").mkdir(parents=True)
    (root / "pipeline.json").write_text(json.dumps({"budget": "full", "seed": 0}))
    policy = small_policy(8, variant="constrained")
    tr = recorded(policy, lengths=(24, 18))
    tr.position[:] = np.nan
    write_traces(root / "traces" / "constrained.parquet", tr)
    write_report(root)
    command = _missing_check_command(root, "constrained")
    assert shlex.split(command) == [
        "gatetrace", "run", "--out", "site", "--stage", "explain", "--variant", "constrained",
    ]  # fmt: skip


# ---- a report of a gatetrace run's and SB3 models' traces: the policies' own settings --------


def test_the_report_does_not_take_an_sb3_models_own_settings_for_a_confound(
    tmp_path: Path, blank_figures: None
) -> None:
    # docs/policy.md: a gatetrace policy's traces record `policy`, an SB3 model's its
    # `extractor` and `sb3` settings; they differ by design between the policies compared
    from gatetrace.report import write_trace_report
    from gatetrace.trace.synthetic import synthetic_traces

    own = {"policy": {"variant": "unconstrained", "lstm_hidden": 64}, "rollout": {"seed": 0}}
    sb3 = {"extractor": {"variant": "unconstrained"}, "sb3": {"algorithm": "PPO"}}
    configs = {"mine": own, "sb3_ppo": {**sb3, "rollout": {"seed": 5}}}
    files = []
    for i, (name, config) in enumerate(configs.items()):
        tr = synthetic_traces(2, 20, seed=i)
        tr.meta.config = config
        tr.position[:] = np.nan
        files.append(write_traces(tmp_path / f"{name}.parquet", tr))
    write_trace_report(files, tmp_path / "rep")
    md = (tmp_path / "rep" / "report.md").read_text(encoding="utf-8")
    assert "| sb3.algorithm | (not set) | PPO |" in md  # (Table 3b shows them)
    found = re.search(r"The trace files were not flown with the same settings \(([^)]*)\)", md)
    assert found, md
    assert found.group(1) == "rollout.seed"  # the one setting that is not the policies' own


# ---- city info gives the heights as city show prints them ------------------------------------


def test_city_info_gives_a_height_in_feet_as_city_show_prints_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # a small site of one's own in WGS84 with a height in feet (docs/city.md: "40 ft")
    box = [[-73.9800, 40.7500], [-73.9790, 40.7500], [-73.9790, 40.7507], [-73.9800, 40.7507]]
    site = tmp_path / "site.geojson"
    site.write_text(json.dumps({"type": "FeatureCollection", "features": [{
        "type": "Feature", "properties": {"building": "yes", "height": "90 ft"},
        "geometry": {"type": "Polygon", "coordinates": [[*box, box[0]]]},
    }]}))  # fmt: skip
    argv = ["--city", str(site), "--resolution", "10"]
    assert main(["city", "info", *argv]) == 0
    info = json.loads(capsys.readouterr().out)
    assert main(["city", "show", *argv, "--out", str(tmp_path / "site.png")]) == 0
    shown = capsys.readouterr().out
    assert info["heights_m"] == [27.432, 27.432]  # 90 × 0.3048 m, not 27.432000000000002
    # one building, of one height (it read "1 buildings 27.432–27.432 m tall")
    assert "(site: 1 building 27.432 m tall over " in shown


# ---- a run of one's own site flown from another folder ----------------------------------------


def test_a_run_of_a_relative_site_flown_from_another_folder_says_where_to_run_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # docs/pipeline.md: a relative city path is read from the folder the command runs in
    from gatetrace.policy import GroupGatedPolicy, PolicyConfig
    from gatetrace.train.envs import env_section

    box = [[100, 100], [200, 100], [200, 180], [100, 180], [100, 100]]
    (tmp_path / "work").mkdir()
    monkeypatch.chdir(tmp_path / "work")
    Path("site.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": [{
        "type": "Feature", "properties": {"height": 40},
        "geometry": {"type": "Polygon", "coordinates": [box]},
    }]}))  # fmt: skip
    section = env_section("default", city="site.geojson", wind="uniform", resolution_m=10.0)
    run = tmp_path / "work" / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"env": section}))
    save_model(run / "model.safetensors", GroupGatedPolicy(PolicyConfig(**SMALL)))
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    argv = ["rollout", str(run), "--trajectories", "1", "--out", "t.parquet", "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ")
    assert "'site.geojson' that the run was trained on does not exist here" in err
    assert f"read from the folder the command runs in ({tmp_path / 'elsewhere'})" in err
    assert "run it where the training ran" in err
    assert not Path("t.parquet").exists()


# ---- an SB3 model's traces on the unwrapped Discrete env --------------------------------------


def test_an_sb3_model_flown_on_its_unwrapped_discrete_env_is_told_to_wrap_the_env_alone() -> None:
    # docs/policy.md: a Discrete(n) env is wrapped as MultiDiscrete([n]) before training; the
    # traces of the model flown on the env left unwrapped: its sizes are SB3's, not a
    # PolicyConfig's that the user could set
    import gymnasium as gym
    import numpy as np
    from stable_baselines3 import PPO

    from gatetrace.errors import GatetraceError
    from gatetrace.groups import GroupSpec
    from gatetrace.policy import policy_preset
    from gatetrace.policy.sb3 import GroupGatedExtractor, Sb3Policy
    from gatetrace.trace.env_rollout import rollout_env

    class Reach(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
        action_space = gym.spaces.Discrete(5)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return np.zeros(3, np.float32), {}

        def step(self, action):
            return np.zeros(3, np.float32), 0.0, True, False, {"is_success": False}

    def wrapped() -> gym.Env:
        space = gym.spaces.MultiDiscrete([5])
        return gym.wrappers.TransformAction(Reach(), lambda a: int(a[0]), space)

    groups = GroupSpec.from_sizes(("goal", "clock"), (2, 1))
    model = PPO("MlpPolicy", wrapped(), n_steps=8, batch_size=8, device="cpu", policy_kwargs={
        "features_extractor_class": GroupGatedExtractor,
        "features_extractor_kwargs": {"config": policy_preset("cpu", groups=groups)}})  # fmt: skip
    with pytest.raises(GatetraceError) as err:
        rollout_env(Sb3Policy(model), gym.vector.SyncVectorEnv([Reach] * 2), dt_s=0.5)
    message = str(err.value)
    assert (
        "wrap each sub-env as gymnasium.wrappers.TransformAction(env, lambda a: int(a[0])"
        in message
    )
    assert "action_nvec" not in message  # (it said to set PolicyConfig action_nvec=(5,))


# ---- a small metric site near the origin: the error names the options that read it -----------


def test_a_small_metric_site_read_as_lon_lat_names_the_options_that_take_it_as_metres(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # docs/city.md: a small site in metres near the origin also lies within ±180/±90
    site = tmp_path / "tiny.geojson"
    box = [[10, 10], [150, 10], [150, 80], [10, 80], [10, 10]]
    site.write_text(json.dumps({"type": "FeatureCollection", "features": [{
        "type": "Feature", "properties": {"height": 20},
        "geometry": {"type": "Polygon", "coordinates": [box]},
    }]}))  # fmt: skip
    assert main(["city", "info", "--city", str(site)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "they span 140° (over 15,540 km)" in err
    # the command line's options, not only the Python keyword crs="local"
    assert "--crs local" in err and "--env-set geojson_crs=local" in err
    assert main(["city", "info", "--city", str(site), "--crs", "local", "--resolution", "10"]) == 0


# ---- analyze --help gives the example trajectory's default, as docs/analysis.md does ----------


def test_analyze_help_says_which_trajectory_the_figures_draw_by_default(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["analyze", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.replace("│", " ").split())
    assert (
        "Trajectory id drawn in the figures (default: the first successful one, else the first)."
        in text
    )
