"""``gatetrace train``: bad options give one clear line and exit status 2."""

from __future__ import annotations

import pytest

from gatetrace.cli import main
from gatetrace.errors import GatetraceError


def test_bad_variant_is_one_line(tmp_path, capsys) -> None:
    assert main(["train", "--out", str(tmp_path / "r"), "--variant", "sideways"]) == 2
    err = capsys.readouterr().err
    assert "variant must be one of unconstrained, constrained, ungated" in err
    assert "Traceback" not in err


def test_bad_preset_and_env_option(tmp_path, capsys) -> None:
    assert main(["train", "--out", str(tmp_path / "r"), "--preset", "gpu"]) == 2
    assert "preset must be one of" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "r"), "--env-set", "nonsense"]) == 2
    assert "FIELD=VALUE" in capsys.readouterr().err


def test_resume_needs_a_checkpoint(tmp_path, capsys) -> None:
    (tmp_path / "empty").mkdir()
    assert main(["train", "--resume", str(tmp_path / "empty")]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    assert main(["train"]) == 2
    assert "--out" in capsys.readouterr().err


def test_resume_names_a_config_that_is_not_json(tmp_path, capsys) -> None:
    # (a broken config.json was "missing or unreadable", sending the user to look for the file)
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text('{"seed": 1', encoding="utf-8")
    assert main(["train", "--resume", str(run)]) == 2
    err = capsys.readouterr().err
    assert f"{run}/config.json is not valid JSON (Expecting" in err and "Traceback" not in err
    (run / "config.json").write_bytes(b"\xff\xfe{")
    assert main(["train", "--resume", str(run)]) == 2
    assert f"{run}/config.json is unreadable ('utf-8' codec" in capsys.readouterr().err
    assert sorted(p.name for p in run.iterdir()) == ["config.json"]


def test_a_cloning_option_without_demonstrations_reads_in_the_singular(tmp_path, capsys) -> None:
    out = str(tmp_path / "r")
    assert main(["train", "--out", out, "--bc-strength", "0.5"]) == 2
    assert "--bc-strength acts on demonstrations: give --demos" in capsys.readouterr().err
    assert main(["train", "--out", out, "--bc-strength", "0.5", "--bc-steps", "10"]) == 2
    assert "--bc-strength, --bc-steps act on demonstrations" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_resume_refuses_run_settings_it_would_ignore(tmp_path, capsys) -> None:
    run = tmp_path / "run"
    run.mkdir()
    for extra in (
        ["--variant", "constrained"],
        ["--out", str(tmp_path / "other")],
        ["--seed", "0"],
    ):
        assert main(["train", "--resume", str(run), *extra]) == 2
        err = capsys.readouterr().err
        assert f"{extra[0]} cannot be given with it" in err
    assert not (tmp_path / "other").exists()
    assert main(["train", "--resume", str(run), "--no-bc-relabel"]) == 2
    assert "--bc-relabel/--no-bc-relabel cannot be given with it" in capsys.readouterr().err
    # what resume may change passes this check and reaches the run folder's own check
    assert main(["train", "--resume", str(run), "--threads", "2", "--no-progress"]) == 2
    assert "no checkpoint" in capsys.readouterr().err


def test_ppo_overrides_are_checked_and_recorded(tmp_path, capsys) -> None:
    from gatetrace.train.run import build_run_config

    assert main(["train", "--out", str(tmp_path / "r"), "--ppo-set", "gama=0.9"]) == 2
    assert "unknown ppo config field: gama" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "r"), "--ppo-set", "gamma=2"]) == 2
    assert "ppo gamma must lie in [0, 1]" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()  # nothing half-written
    config = build_run_config(preset="cpu", ppo_overrides={"gamma": 0.995, "buffer_size": 8192})
    assert config.ppo.gamma == 0.995 and config.ppo.num_envs == 128
    assert config.ppo.batch_size == 512  # the rest stays the preset's


def test_device_setting_is_checked_and_auto_falls_back_to_the_cpu(tmp_path, capsys) -> None:
    import torch

    from gatetrace._device import resolve_device

    assert main(["train", "--out", str(tmp_path / "r"), "--device", "tpu"]) == 2
    assert "train device must be 'cpu', 'cuda', 'cuda:N' or 'auto'" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert main(["train", "--out", str(tmp_path / "r"), "--device", "cuda"]) == 2
        assert "is not available here" in capsys.readouterr().err
        assert resolve_device("train", "auto") == torch.device("cpu")
    assert not (tmp_path / "r").exists()


def test_policy_overrides_are_checked(tmp_path, capsys) -> None:
    from gatetrace.train.run import build_run_config

    out = str(tmp_path / "r")
    assert main(["train", "--out", out, "--policy-set", 'input_gain={"altitude": 2}']) == 2
    assert "input_gain names unknown group: altitude" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
    config = build_run_config(preset="cpu", policy_overrides={"input_gain": {"goal": 20.0}})
    assert config.policy.input_gain == {"goal": 20.0} and config.policy.fusion_width == 64


def test_the_variant_is_refused_in_policy_set(tmp_path, capsys, monkeypatch) -> None:
    # (--policy-set variant=ungated won over --variant constrained without a word, and trained
    # a run of another variant than the one asked for)
    from gatetrace.train.run import build_run_config

    def work(*args, **kwargs):
        raise AssertionError("the run was started")

    monkeypatch.setattr("gatetrace.train.run.make_vector_env", work)
    out = str(tmp_path / "r")
    args = ["--env-preset", "small", "--no-progress", "--policy-set", "variant=ungated"]
    for extra in (["--variant", "constrained"], []):
        assert main(["train", "--out", out, *args, *extra]) == 2
        err = capsys.readouterr().err
        assert "--policy-set cannot set the gate variant (variant=ungated)" in err
        assert "give it with --variant" in err and "Traceback" not in err
        assert not (tmp_path / "r").exists()
    with pytest.raises(GatetraceError, match="cannot set the gate variant"):
        build_run_config(variant="constrained", policy_overrides={"variant": "constrained"})
    assert build_run_config(variant="ungated").policy.variant == "ungated"


def test_recipe_sets_options_that_explicit_ones_override() -> None:
    from gatetrace.train.run import RECIPES, build_run_config

    c = build_run_config(recipe="cloning", env_preset="small")
    assert c.train.demos == "scripted" and c.train.bc_pretrain_steps == 16000
    assert c.train.demo_episodes == 300
    assert c.ppo.beta == 0.0 and c.policy.detach_critic is True
    assert c.policy.input_gain == RECIPES["cloning"]["policy_overrides"]["input_gain"]
    d = build_run_config(
        recipe="cloning", env_preset="small", bc_pretrain_steps=10, ppo_overrides={"beta": 0.01},
        policy_overrides={"detach_critic": False},
    )  # fmt: skip
    assert d.train.bc_pretrain_steps == 10 and d.ppo.beta == 0.01
    assert d.policy.detach_critic is False and d.policy.input_gain == c.policy.input_gain
    # the sharpened recipe: the cloning one with its own cloning settings
    e = build_run_config(recipe="sharp", env_preset="small", bc_sharpen=2.0)
    assert (e.train.demo_episodes, e.train.bc_pretrain_steps) == (1000, 24000)
    assert e.train.bc_pretrain_decay and e.train.bc_relabel and e.train.bc_strength == 2.0
    assert e.train.bc_sharpen == 2.0 and e.policy == c.policy
    # PPO at 3e-4 after a clone at the cpu preset's 1e-3
    assert e.train.bc_pretrain_lr == 1e-3 and e.ppo.learning_rate == 3e-4
    assert e.ppo == c.ppo.replace(learning_rate=3e-4)
    assert RECIPES["cloning"]["demo_episodes"] == 300  # not changed by the other recipe
    with pytest.raises(GatetraceError, match="recipe must be one of cloning, sharp"):
        build_run_config(recipe="magic")
    # the run records the recipe's name (provenance: a report names it), not only its options
    from gatetrace.train.config import RunConfig

    assert (c.recipe, e.recipe, build_run_config(env_preset="small").recipe) == (
        "cloning", "sharp", None,
    )  # fmt: skip
    assert RunConfig.from_dict(e.to_dict()) == e
    old = {k: v for k, v in e.to_dict().items() if k != "recipe"}  # a run of before the field
    assert RunConfig.from_dict(old).recipe is None
    with pytest.raises(GatetraceError, match="run config recipe must be a name or null, got 3"):
        RunConfig.from_dict({**old, "recipe": 3})


def test_resume_with_total_steps_moves_the_end(tmp_path, capsys) -> None:
    import json

    run = tmp_path / "run"
    base = ["--env-preset", "small", "--no-progress", "--summary-freq", "4096"]
    assert main(["train", "--out", str(run), "--total-steps", "8192", *base]) == 0
    assert main(["train", "--resume", str(run), "--total-steps", "12288", "--no-progress"]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["env_steps"] == 12288 and summary["updates"] == 3
    # each reward component's mean episode return, before the resume and after it: the
    # scalar reward is their sum, so theirs is the Cumulative Reward (float32 rewards summed)
    import csv

    from gatetrace.env import REWARD_COMPONENTS
    from gatetrace.train.metrics import reward_tags

    tags = reward_tags(REWARD_COMPONENTS)
    assert "Reward/Distance" in tags and "Reward/Collision" in tags
    with (run / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["step"] for r in rows] == ["4096", "8192", "12288"]
    for r in rows:
        total = sum(float(r[t]) for t in tags)  # (random flight: episodes end in each period)
        assert total == pytest.approx(float(r["Environment/Cumulative Reward"]), abs=1e-4), r
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["train"]["total_steps"] == 12288 and cfg["recipe"] is None  # (no --recipe)
    # ending a run at its own step count finishes it at once, with its model files; a resume
    # that changes the end keeps the rest of the record (the recipe's name was dropped)
    (run / "config.json").write_text(json.dumps({**cfg, "recipe": "cloning"}))
    (run / "model.safetensors").unlink()
    assert main(["train", "--resume", str(run), "--total-steps", "12288", "--no-progress"]) == 0
    assert (run / "model.safetensors").is_file()
    assert json.loads((run / "config.json").read_text())["recipe"] == "cloning"
    assert json.loads((run / "summary.json").read_text())["updates"] == 3
    # an end before the steps done is refused (it is the new end, not the steps to add)
    before = {f.name: f.read_bytes() for f in run.rglob("*") if f.is_file()}
    assert main(["train", "--resume", str(run), "--total-steps", "4096", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "--total-steps 4,096 is below the 12,288 environment steps" in err
    assert {f.name: f.read_bytes() for f in run.rglob("*") if f.is_file()} == before


def test_a_damaged_newest_checkpoint_names_the_older_one(tmp_path, capsys) -> None:
    import json

    run = tmp_path / "run"
    base = ["--env-preset", "small", "--no-progress", "--summary-freq", "4096"]
    every = ["--checkpoint-interval", "4096"]
    assert main(["train", "--out", str(run), "--total-steps", "8192", *every, *base]) == 0
    ckpts = sorted((run / "checkpoints").glob("ckpt_*.safetensors"))
    assert len(ckpts) == 2
    data = bytearray(ckpts[-1].read_bytes())
    data[-100] ^= 0xFF  # one flipped byte in the tensors
    ckpts[-1].write_bytes(bytes(data))
    assert main(["train", "--resume", str(run), "--total-steps", "12288", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"older checkpoint is there ({ckpts[0].name}" in err and ckpts[-1].name in err
    # a checkpoint that reads but is of other settings gets no such advice (an older one is too)
    import shutil

    other = tmp_path / "other"
    shutil.copytree(run, other)
    shutil.copy(ckpts[0], other / "checkpoints" / ckpts[-1].name)  # intact again
    cfg = json.loads((other / "config.json").read_text())
    cfg["train"]["stop_at_rolling"] = 0.5
    (other / "config.json").write_text(json.dumps(cfg))
    assert main(["train", "--resume", str(other), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "other settings (stop_at_rolling)" in err and "older checkpoint" not in err
    # moved away as the message says, the run resumes from the older one
    ckpts[-1].rename(tmp_path / ckpts[-1].name)
    assert main(["train", "--resume", str(run), "--total-steps", "12288", "--no-progress"]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["env_steps"] == 12288 and summary["updates"] == 3
    steps = [int(r.split(",")[0]) for r in (run / "metrics.csv").read_text().splitlines()[1:]]
    assert steps == [4096, 8192, 12288]


def test_a_run_lost_before_its_first_checkpoint_starts_again(tmp_path, capsys, monkeypatch) -> None:
    import json
    import shutil

    import torch
    from safetensors.torch import load_file

    from gatetrace._threads import set_compute_threads

    # the runs ask for 2 threads (recorded here) but train on 1: two threads on a busy 2-core
    # machine made this test take minutes (test_train.py checks that the count is applied)
    asked: list[int] = []

    def one_thread(threads: int) -> None:
        asked.append(threads)
        set_compute_threads(1)

    monkeypatch.setattr("gatetrace.train.trainer.set_compute_threads", one_thread)
    base = ["--env-preset", "small", "--no-progress", "--summary-freq", "4096"]
    whole, lost = tmp_path / "whole", tmp_path / "lost"
    assert (
        main(["train", "--out", str(whole), "--total-steps", "8192", "--threads", "2", *base]) == 0
    )
    # what a run killed during its first updates leaves: config.json and a metrics start
    lost.mkdir()
    shutil.copy(whole / "config.json", lost / "config.json")
    (lost / "metrics.csv").write_text("step\n4096\n")
    (lost / "tb").mkdir()
    assert main(["train", "--out", str(lost), "--total-steps", "8192", *base]) == 2
    assert f"use --resume {lost}" in capsys.readouterr().err
    assert main(["train", "--resume", str(lost), "--no-progress"]) == 0
    a, b = load_file(whole / "model.safetensors"), load_file(lost / "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)  # the same run as uninterrupted
    rows = (lost / "metrics.csv").read_text().splitlines()
    assert rows[0] == (whole / "metrics.csv").read_text().splitlines()[0] and len(rows) == 3
    # the thread count is the run's own unless --threads is given
    assert json.loads((lost / "config.json").read_text())["train"]["threads"] == 2
    assert asked == [2, 2]  # the whole run's and the restarted one's
    # a finished run that lost its checkpoints is not trained over
    shutil.rmtree(whole / "checkpoints")
    before = (whole / "model.safetensors").read_bytes()
    assert main(["train", "--resume", str(whole), "--no-progress"]) == 2
    assert capsys.readouterr().err.startswith(
        f"error: {whole} holds a finished run (its model.safetensors) but no checkpoint to "
        "resume from ("
    )
    assert (whole / "model.safetensors").read_bytes() == before


@pytest.mark.parametrize(
    ("option", "needle"),
    [
        (["--env-set", "nosuch=1"], "unknown env setting: nosuch; the settings are city, "),
        (["--env-set", "nosuch=1", "--env-set", "other=2"], "unknown env settings: nosuch, other;"),
        (["--env-set", "dt_s=fast"], "env dt_s must be a number, got 'fast'"),
        (["--ppo-set", "learning_rate=abc"], "ppo learning_rate must be a number, got 'abc'"),
        (["--ppo-set", "num_epoch=2.5"], "ppo num_epoch must be an integer, got 2.5"),
        (["--ppo-set", "gama=1"], "unknown ppo config field: gama; the config fields are "),
        (["--policy-set", "nosuch=1"], "the config fields are groups, variant, embed_large"),
        (["--policy-set", "head_hidden=5"], "policy head_hidden must be a list of integers"),
        (["--policy-set", 'input_gain={"goal": "x"}'], "input_gain must be an object of numbers"),
        (["--policy-set", "gate_eps=abc"], "policy gate_eps must be a number, got 'abc'"),
    ],
)
def test_override_names_and_types_are_checked(tmp_path, capsys, option, needle) -> None:
    assert main(["train", "--out", str(tmp_path / "r"), *option]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    ("option", "needle"),
    [
        (["--bc-pretrain-steps", "100"], "--bc-pretrain-steps"),
        (["--bc-strength", "1.0"], "--bc-strength"),
        (["--bc-steps", "4096"], "--bc-steps"),
        (["--demo-episodes", "50"], "--demo-episodes"),
        (["--demos", "d.npz", "--demo-episodes", "50"], "--demo-episodes flies the scripted"),
        (
            ["--demos", "scripted", "--demo-episodes", "2", "--bc-pretrain-decay"],
            "--bc-pretrain-decay acts on the cloning pretraining: give --bc-pretrain-steps N",
        ),
    ],
)
def test_cloning_options_without_their_demonstrations_are_refused(
    tmp_path, capsys, option, needle
) -> None:
    # (each was ignored without a word: the run trained plain PPO, or cloned without them)
    short = ["--env-preset", "small", "--total-steps", "4096", "--no-progress"]
    assert main(["train", "--out", str(tmp_path / "r"), *short, *option]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert not (tmp_path / "r").exists()


def test_a_recipe_clones_a_demonstration_file_with_its_other_settings() -> None:
    from gatetrace.train.run import build_run_config

    c = build_run_config(recipe="cloning", env_preset="small", demos="d.npz")
    assert c.train.demos == "d.npz" and c.train.bc_pretrain_steps == 16000


def test_a_device_that_is_not_there_is_refused_before_demonstrations_and_env(
    tmp_path, capsys, monkeypatch
) -> None:
    def work(*args, **kwargs):
        raise AssertionError("demonstrations were recorded or an env built before the check")

    monkeypatch.setattr("gatetrace.train.run.record_scripted", work)
    monkeypatch.setattr("gatetrace.train.run.make_vector_env", work)
    run = tmp_path / "r"
    args = ["--env-preset", "small", "--demos", "scripted", "--device", "cuda:99", "--no-progress"]
    assert main(["train", "--out", str(run), *args]) == 2
    assert "device 'cuda:99' is not available here" in capsys.readouterr().err
    assert not run.exists()


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ('groups={"goal": [0, 3], "rest": [3, 10]}', "grouping covers 10 observation entries"),
        ("action_nvec=[2, 2, 2]", "action heads MultiDiscrete([2, 2, 2])"),
        ("action_nvec=[3, 3]", "action heads MultiDiscrete([3, 3])"),
    ],
)
def test_a_network_that_does_not_fit_the_env_is_refused_before_demonstrations_and_env(
    tmp_path, capsys, monkeypatch, override, needle
) -> None:
    # (it was refused by the trainer, after the scripted demonstrations were flown and the env,
    # with its wind library, built: minutes with a recipe on the built-in city)
    def work(*args, **kwargs):
        raise AssertionError("demonstrations were recorded or an env built before the check")

    monkeypatch.setattr("gatetrace.train.run.record_scripted", work)
    monkeypatch.setattr("gatetrace.train.run.make_vector_env", work)
    run = tmp_path / "r"
    args = ["--env-preset", "small", "--demos", "scripted", "--no-progress"]
    assert main(["train", "--out", str(run), "--policy-set", override, *args]) == 2
    err = capsys.readouterr().err
    assert needle in err and "urban-drone env" in err and "Traceback" not in err
    assert not run.exists()


def test_a_stopped_run_ends_the_command_as_an_interrupt(tmp_path, capsys, monkeypatch) -> None:
    # (Ctrl-C or SIGTERM wrote the checkpoint and summary.json, and then the command exited 0,
    # as a finished run does: a script went on to the next step, `gatetrace run` to the next
    # variant's training)
    import json
    import os
    import signal

    from gatetrace.train import checkpoint as ckpt
    from gatetrace.train.trainer import Trainer

    real = Trainer.collect

    def collect(self) -> None:
        if self.update_count == 0:
            os.kill(os.getpid(), signal.SIGTERM)  # the stop request, during the first update
        real(self)

    monkeypatch.setattr(Trainer, "collect", collect)
    run = tmp_path / "r"
    args = ["--env-preset", "small", "--total-steps", "8192", "--no-progress"]
    # (SIGTERM exits 128 + 15 as every command does; it exited 130, as a Ctrl-C)
    assert main(["train", "--out", str(run), *args]) == 143
    assert capsys.readouterr().err == (  # (one line: a second, "interrupted", followed it)
        f"terminated: continue the run with gatetrace train --resume {run}\n"
    )
    assert json.loads((run / "summary.json").read_text())["interrupted"]
    assert ckpt.latest_checkpoint(run) is not None and not (run / "model.safetensors").exists()


def test_a_run_stopped_in_its_last_update_is_finished_and_says_so(
    tmp_path, capsys, monkeypatch
) -> None:
    # (it was marked interrupted and wrote no model, though it had done all its steps)
    import json
    import os
    import signal

    from gatetrace.train.trainer import Trainer

    real = Trainer.collect

    def collect(self) -> None:
        os.kill(os.getpid(), signal.SIGTERM)  # during the only update
        real(self)

    monkeypatch.setattr(Trainer, "collect", collect)
    run = tmp_path / "r"
    args = ["--env-preset", "small", "--total-steps", "4096", "--no-progress"]
    assert main(["train", "--out", str(run), *args]) == 143  # stopped, as asked
    err = capsys.readouterr().err
    assert err.startswith("terminated: the run had done all its 4,096 steps when it was stopped")
    assert err.count("\n") == 1  # (one line)
    assert "--resume" not in err
    assert (run / "model.safetensors").is_file()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["interrupted"] is False and summary["env_steps"] == 4096


def test_the_threads_help_names_both_libraries_it_sets() -> None:
    import typer

    from gatetrace.cli import app

    params = {p.name: p for p in typer.main.get_command(app).commands["train"].params}
    # (set_compute_threads sets numba's count too; the help said "torch threads")
    assert params["threads"].help.startswith("torch and numba threads")


@pytest.mark.parametrize(
    ("argv", "line"),
    [
        (
            ["train", "--env-set", 'wind_schedule={"speed_mps": 3'],
            "error: --env-set wind_schedule: '{\"speed_mps\": 3' is not valid JSON "
            "(Expecting ',' delimiter at character 16)",
        ),
        (
            ["train", "--policy-set", "head_hidden=[32, 32"],
            "error: --policy-set head_hidden: '[32, 32' is not valid JSON "
            "(Expecting ',' delimiter at character 8)",
        ),
        (
            ["run", "--budget", "full", "--env-set", 'start_corner="sw'],
            "error: --env-set start_corner: '\"sw' is not valid JSON "
            "(Unterminated string starting at character 1)",
        ),
    ],
)
def test_a_setting_that_starts_as_json_but_does_not_parse_is_refused(
    argv, line, tmp_path, monkeypatch, capsys
) -> None:
    # (it reached the config as a string: "wind_schedule must be an object, got '{...'")
    monkeypatch.chdir(tmp_path)
    assert main([*argv, "--out", "OUT"]) == 2
    assert capsys.readouterr().err.strip() == line
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("damage", ["empty", "compressed data"])
def test_an_empty_or_damaged_demonstration_file_is_one_line(tmp_path, capsys, damage) -> None:
    # an empty file's EOFError reached the command line's parser, which answered it with a bare
    # Abort traceback and no word on what was wrong; damaged compressed data was a zlib.error
    # traceback
    import numpy as np

    demos = tmp_path / "d.npz"
    if damage == "empty":
        demos.write_bytes(b"")
    else:
        obs = np.random.default_rng(0).random((50, 40), dtype=np.float32)
        np.savez_compressed(demos, obs=obs, actions=np.zeros(3, np.int64),
                            starts=np.zeros(3, bool), meta=np.array("{}"))  # fmt: skip
        raw = bytearray(demos.read_bytes())
        raw[60:80] = b"\xff" * 20  # (inside the first member's deflate stream)
        demos.write_bytes(bytes(raw))
    short = ["--env-preset", "small", "--total-steps", "4096", "--no-progress"]
    assert main(["train", "--out", str(tmp_path / "r"), *short, "--demos", str(demos)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {demos} is not a readable demonstration file: ") and (
        "\n" not in err
    ), err
    assert not (tmp_path / "r").exists()


def test_resume_of_a_missing_folder_or_a_file_says_so(tmp_path, capsys) -> None:
    # each said "has no checkpoint to resume from", as if a run were there
    assert main(["train", "--resume", str(tmp_path / "nope")]) == 2
    assert capsys.readouterr().err == f"error: run folder {tmp_path / 'nope'} does not exist\n"
    (tmp_path / "model.safetensors").write_bytes(b"x")
    assert main(["train", "--resume", str(tmp_path / "model.safetensors")]) == 2
    err = capsys.readouterr().err
    assert (
        err == f"error: --resume names a run folder; {tmp_path / 'model.safetensors'} is a file\n"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.safetensors"]
    # a folder that holds no run (no config.json, no checkpoint) says so, and stays as it was
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    assert main(["train", "--resume", str(tmp_path / "other")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {tmp_path / 'other'} holds no training run (no config.json")
    assert sorted(p.name for p in (tmp_path / "other").iterdir()) == ["notes.txt"]


def test_train_never_replaces_files_of_a_folder_without_a_run(tmp_path, capsys) -> None:
    # a folder holding a summary.json (no run) was trained into, and the summary replaced
    out = tmp_path / "mine"
    out.mkdir()
    (out / "summary.json").write_text('{"mine": 1}')
    (out / "notes.txt").write_text("keep")
    short = ["--env-preset", "small", "--total-steps", "4096", "--no-progress"]
    assert main(["train", "--out", str(out), *short]) == 2
    assert capsys.readouterr().err == (
        f"error: {out} holds summary.json but no run (no config.json); the run would replace it: "
        "give --out a new or empty folder\n"
    )
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "summary.json"]
    assert (out / "summary.json").read_text() == '{"mine": 1}'


def test_train_on_a_geojson_site_says_once_what_its_building_tags_skipped(tmp_path, capsys) -> None:
    """As ``city show`` and ``wind build`` print them, before the run (here refused at once:
    its altitude is above the ceiling), on stderr, as the standard output is the summary."""
    import json

    from gatetrace.env.config import EnvConfig
    from test_city_cli import _squares_geojson

    path = _squares_geojson(tmp_path / "osm.geojson", [(400, 400), (450, 400), (400, 450)])
    data = json.loads(path.read_text())
    data["features"][0]["properties"]["building"] = "yes"
    data["features"][1]["properties"]["building"] = "no"  # (and the third has no tag)
    path.write_text(json.dumps(data))
    notes = [
        "note: 1 GeoJSON polygon tagged building=no (not a building, as OpenStreetMap has it) "
        "was skipped",
        "note: 1 GeoJSON polygon without a building tag was skipped (the file tags its "
        "buildings; 1 tagged)",
    ]
    city = f"city={json.dumps(str(path))}"
    argv = ["train", "--out", str(tmp_path / "r"), "--env-set", city, "--env-set",
            "wind=\"uniform\"", "--env-set", "altitude_m=1000"]  # fmt: skip
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert lines[:2] == notes and sum(line.startswith("note:") for line in lines) == 2
    assert "altitude_m (1000 m) must be below the ceiling" in lines[-1] and not captured.out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["osm.geojson"]
    # a built-in city has none; a resumed run on the site says them too
    assert main(["train", "--out", str(tmp_path / "r"), "--env-set", "altitude_m=1000"]) == 2
    assert "note:" not in capsys.readouterr().err
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"env": EnvConfig(city=str(path)).to_dict()}))
    assert main(["train", "--resume", str(run)]) == 2
    assert capsys.readouterr().err.splitlines()[:2] == notes


@pytest.mark.parametrize("forged", ["checkpoint", "config.json"])
def test_resume_refuses_a_checkpoint_of_another_network_before_building_one(
    tmp_path, capsys, monkeypatch, forged
) -> None:
    # (a config.json of huge widths, or a checkpoint of another preset, built config.json's
    # network, the demonstrations and the env before the checkpoint was found not to fit)
    import json

    import torch

    from gatetrace.train import checkpoint as ckpt
    from gatetrace.train import run as run_mod
    from gatetrace.train.run import build_run_config

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    config = build_run_config(env_preset="small").to_dict()
    other = build_run_config(env_preset="small", preset="paper").to_dict()
    stored = json.loads(json.dumps(config if forged == "config.json" else other))
    if forged == "config.json":
        config["policy"].update(fusion_width=65536, trunk_width=65536, trunk_depth=256)
    (run / "config.json").write_text(json.dumps(config))
    n = ckpt.parameter_count(run_mod.PolicyConfig.from_dict(stored["policy"]))
    ckpt.write_file(
        run / "checkpoints" / "ckpt_00000001.safetensors", {"model.w": torch.zeros(n)},
        ckpt.CHECKPOINT_FORMAT, {"config": stored},
    )  # fmt: skip

    def never(*_a, **_k):
        raise AssertionError("built before the checkpoint was checked")

    monkeypatch.setattr(run_mod, "make_vector_env", never)
    monkeypatch.setattr(run_mod, "check_fits_memory", never)
    before = {f: f.read_bytes() for f in run.rglob("*") if f.is_file()}
    assert main(["train", "--resume", str(run), "--no-progress"]) == 2
    err = capsys.readouterr().err
    want = ckpt.parameter_count(run_mod.PolicyConfig.from_dict(config["policy"]))
    differ = (
        "policy.fusion_width, policy.trunk_depth, policy.trunk_width"
        if forged == "config.json"
        else "policy.embed_large, policy.embed_small, policy.fusion_layers"
    )
    assert (
        f"ckpt_00000001.safetensors was written by a run with other policy settings ({differ}"
    ) in err
    assert (
        f"than {run / 'config.json'}; its network holds {n:,} weights, the config's {want:,}:"
        in err
    )
    assert "Traceback" not in err
    assert {f: f.read_bytes() for f in run.rglob("*") if f.is_file()} == before
    # the same number of weights, another variant: refused as early, the counts not given
    config["policy"].update(stored["policy"], variant="constrained")
    (run / "config.json").write_text(json.dumps(config))
    assert main(["train", "--resume", str(run), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "other policy settings (policy.variant) than" in err and "weights" not in err
    # stored settings that match, a far smaller network: a forged config.json or checkpoint
    stored["policy"].update(config["policy"], fusion_width=65536, trunk_depth=256)
    config["policy"] = stored["policy"]
    (run / "config.json").write_text(json.dumps(config))
    ckpt.write_file(
        run / "checkpoints" / "ckpt_00000001.safetensors", {"model.w": torch.zeros(n)},
        ckpt.CHECKPOINT_FORMAT, {"config": stored},
    )  # fmt: skip
    assert main(["train", "--resume", str(run), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"its network holds {n:,} weights" in err and "a far larger network" in err


def test_resume_of_a_checkpoint_whose_settings_fail_its_checksum_says_it_is_damaged(
    tmp_path, capsys, monkeypatch
) -> None:
    # (its header read as another run's settings, before the full load found the damage)
    import json

    import torch
    from safetensors.torch import save_file

    from gatetrace.train import checkpoint as ckpt
    from gatetrace.train import run as run_mod
    from gatetrace.train.run import build_run_config

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    config = build_run_config(env_preset="small").to_dict()
    (run / "config.json").write_text(json.dumps(config))
    other = json.loads(json.dumps(config))
    other["policy"]["variant"] = "constrained"  # the damage: one setting changed
    n = ckpt.parameter_count(run_mod.PolicyConfig.from_dict(config["policy"]))
    path = run / "checkpoints" / "ckpt_00000001.safetensors"
    ckpt.write_file(path, {"model.w": torch.zeros(n)}, ckpt.CHECKPOINT_FORMAT, {"config": config})
    with ckpt.safe_open(str(path), framework="pt") as f:
        header = dict(f.metadata())
    header["meta"] = json.dumps({"config": other}, sort_keys=True)  # the stored checksum kept
    save_file({"model.w": torch.zeros(n)}, str(path), metadata=header)
    assert ckpt.peek_file(path)[1]["config"]["policy"]["variant"] == "constrained"

    def never(*_a, **_k):
        raise AssertionError("the env was built")

    monkeypatch.setattr(run_mod, "make_vector_env", never)
    assert main(["train", "--resume", str(run), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("error:") == 1 and "other policy settings" not in err
    assert "is damaged: its tensors and metadata do not match the stored checksum" in err
    # an older checkpoint there is named, as the full load names it
    older = run / "checkpoints" / "ckpt_00000000.safetensors"
    ckpt.write_file(older, {"model.w": torch.zeros(n)}, ckpt.CHECKPOINT_FORMAT, {"config": config})
    assert main(["train", "--resume", str(run), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "do not match the stored checksum. An older checkpoint is there" in err
    assert f"(ckpt_00000000.safetensors): move {path.name} out of" in err


def test_resume_of_a_config_of_a_newer_gatetrace_says_so(tmp_path, capsys) -> None:
    # (its new settings were "unknown" ones, which sent the user looking for a typo)
    import json

    from gatetrace.train.run import build_run_config

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    config = build_run_config(env_preset="small").to_dict()
    config["train"]["new_setting"] = 1
    for version, newer in (("99.0.0", True), ("0.1.0", False)):
        (run / "config.json").write_text(json.dumps({**config, "gatetrace_version": version}))
        (run / "checkpoints" / "ckpt_00000001.safetensors").write_bytes(b"x")
        assert main(["train", "--resume", str(run), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert "new_setting" in err and "Traceback" not in err
        assert ("(written by gatetrace 99.0.0, newer than this " in err) is newer


def test_the_progress_bar_goes_to_stderr_and_the_summary_alone_to_stdout(
    tmp_path, capsys, monkeypatch
) -> None:
    import json

    # (the bar was drawn on rich's default console, stdout: `train … > log` got its frames
    # around the summary a script reads)
    monkeypatch.setenv("TTY_COMPATIBLE", "1")  # (stderr taken for a terminal)
    args = ["--env-preset", "small", "--total-steps", "4096", "--summary-freq", "4096"]
    for argv, steps in (
        (["--out", str(tmp_path / "r"), *args], 4096),
        (["--resume", str(tmp_path / "r"), "--total-steps", "8192"], 8192),
    ):
        assert main(["train", *argv]) == 0
        printed = capsys.readouterr()
        assert f"{steps:,}/{steps:,} steps" in printed.err
        assert json.loads(printed.out)["env_steps"] == steps  # (the summary, nothing else)
        assert "━" not in printed.out and "\x1b" not in printed.out
    import rich

    assert not rich.get_console().stderr  # (rich's default console is left as it was)
