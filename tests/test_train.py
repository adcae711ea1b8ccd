"""The trainer: determinism, exact resume, checkpoint safety, run-folder products, convergence."""

from __future__ import annotations

import csv
import json
import os
import re
import signal
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gatetrace.errors import GatetraceError
from gatetrace.policy import policy_preset
from gatetrace.train import checkpoint as ckpt
from gatetrace.train.config import PPOConfig, RunConfig, TrainConfig, ppo_preset
from gatetrace.train.metrics import (
    METRIC_COLUMNS,
    EpisodeTracker,
    cumulative_convergence_episode,
    reward_tags,
    rolling_convergence_episode,
)
from gatetrace.train.toy import TOY_GROUPS, ReachVectorEnv
from gatetrace.train.trainer import Trainer

torch.set_num_threads(1)

SMALL_POLICY = policy_preset("cpu", groups=TOY_GROUPS).replace(
    embed_large=8, embed_small=4, gate_hidden=8, fusion_width=16, raw_width=16, trunk_width=16,
    lstm_hidden=8,
)  # fmt: skip
SMALL_PPO = PPOConfig(buffer_size=64, batch_size=32, time_horizon=8, sequence_length=4)


def _config(
    total_steps: int = 64 * 4, checkpoint_every: int = 64 * 2, variant: str = "unconstrained"
) -> RunConfig:
    train = TrainConfig(
        total_steps=total_steps,
        seed=3,
        summary_freq=64,
        checkpoint_interval=checkpoint_every,
        export_onnx=False,
    )
    return RunConfig(SMALL_POLICY.replace(variant=variant), SMALL_PPO, train, preset="test")


def _trainer(tmp_path, name: str, config: RunConfig | None = None) -> Trainer:
    config = config or _config()
    return Trainer(ReachVectorEnv(config.ppo.num_envs), config, tmp_path / name)


def _params(trainer: Trainer) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in trainer.policy.state_dict().items()}


def test_same_seed_same_first_updates(tmp_path) -> None:
    a, b = _trainer(tmp_path, "a"), _trainer(tmp_path, "b")
    for t in (a, b):
        t._start_segment()
        for _ in range(2):
            t.collect()
            t.update()
    pa, pb = _params(a), _params(b)
    assert all(torch.equal(pa[k], pb[k]) for k in pa)
    # and a different seed gives a different network
    other = Trainer(
        ReachVectorEnv(8), _config().__class__(**{**_config().__dict__, "train": TrainConfig(
            total_steps=256, seed=4, export_onnx=False)}), tmp_path / "c")  # fmt: skip
    assert not all(torch.equal(pa[k], v) for k, v in _params(other).items())


class _ComponentReach(ReachVectorEnv):
    """The reach task with its reward split into three named components in the info: the
    time penalty, the success bonus and the rest (motion and crash)."""

    reward_components = ("time", "success_bonus", "motion")

    def step(self, actions):
        obs, reward, terminated, truncated, infos = super().step(actions)
        time_, bonus = np.full(self.num_envs, -0.01), 5.0 * infos["is_success"]
        comps = np.stack([time_, bonus, reward - time_ - bonus], axis=1)
        return obs, reward, terminated, truncated, {**infos, "reward_components": comps}


def test_resume_continues_exactly(tmp_path) -> None:
    full = Trainer(_ComponentReach(8), _config(), tmp_path / "full")
    full.train()

    class Interrupt(Exception):
        pass

    class CrashingEnv(_ComponentReach):
        calls = 0

        def step(self, actions):
            CrashingEnv.calls += 1
            if CrashingEnv.calls == 8 * 3 + 5:  # inside the 4th update, after the checkpoint
                raise Interrupt
            return super().step(actions)

    config = _config()
    crashed = Trainer(CrashingEnv(8), config, tmp_path / "resumed")
    with pytest.raises(Interrupt):
        crashed.train()
    latest = ckpt.latest_checkpoint(tmp_path / "resumed")
    assert latest is not None and latest.name == "ckpt_0000002.safetensors"
    resumed = Trainer(_ComponentReach(8), config, tmp_path / "resumed")
    resumed.load_checkpoint(latest)
    resumed.train()
    pf, pr = _params(full), _params(resumed)
    assert all(torch.equal(pf[k], pr[k]) for k in pf)
    assert np.array_equal(full.tracker.outcomes, resumed.tracker.outcomes)
    rows = [list(csv.DictReader(open(tmp_path / n / "metrics.csv"))) for n in ("full", "resumed")]
    assert len(rows[0]) == len(rows[1]) == 4
    tags = reward_tags(_ComponentReach.reward_components)
    assert tags == ("Reward/Time", "Reward/Success Bonus", "Reward/Motion")
    for ra, rb in zip(*rows, strict=True):
        for key in ("step", "episodes", "Losses/Value Loss", "Success/Cumulative Rate", *tags):
            assert ra[key] == rb[key]
    # the rows after the resume hold component returns, summing to the episodes' return
    ended = [r for r in rows[1][2:] if r["Environment/Cumulative Reward"] != "nan"]
    assert ended, "no episode ended after the resume: the comparison checked only NaNs"
    for r in ended:
        total = sum(float(r[t]) for t in tags)
        assert total == pytest.approx(float(r["Environment/Cumulative Reward"]), abs=1e-5)
    # TensorBoard keeps the row at the checkpoint's step too (64, 128 | 192, 256)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    for name in ("full", "resumed"):
        acc = EventAccumulator(str(tmp_path / name / "tb"))
        acc.Reload()
        steps = sorted({e.step for e in acc.Scalars("Losses/Value Loss")})
        assert steps == [64, 128, 192, 256], (name, steps)
        # the component returns under their tags, at the rows where an episode ended
        want = [int(r["step"]) for r in rows[0] if r["Reward/Time"] != "nan"]
        assert sorted({e.step for e in acc.Scalars("Reward/Time")}) == want, name


def test_run_folder_products(tmp_path) -> None:
    config = _config(total_steps=128, checkpoint_every=10**6)
    trainer = Trainer(ReachVectorEnv(8), config.__class__(
        config.policy, config.ppo, config.train.replace(export_onnx=True), preset="test"),
        tmp_path / "run")  # fmt: skip
    summary = trainer.train()
    run = tmp_path / "run"
    for name in ("config.json", "metrics.csv", "model.safetensors", "model.onnx", "summary.json"):
        assert (run / name).is_file(), name
    assert any((run / "tb").iterdir())
    header = next(csv.reader(open(run / "metrics.csv")))
    assert tuple(header[: len(METRIC_COLUMNS)]) == METRIC_COLUMNS
    assert (
        json.loads((run / "summary.json").read_text())["env_steps"] == summary["env_steps"] == 128
    )
    policy, cfg = ckpt.load_policy(run)
    assert cfg == config.policy
    obs = torch.randn(3, 10)
    ref = trainer.policy(obs, trainer.policy.initial_state(3))
    got = policy(obs, policy.initial_state(3))
    torch.testing.assert_close(got.logits, ref.logits)
    policy2, _ = ckpt.load_policy(ckpt.latest_checkpoint(run))
    torch.testing.assert_close(policy2(obs, policy2.initial_state(3)).gates, ref.gates)


def test_two_identical_runs_write_the_same_model_file(tmp_path) -> None:
    """Same seed, same settings: the same bytes (the safetensors writer alone orders its
    metadata differently from write to write, which gave files with different SHA-256s)."""
    for name in ("a", "b"):
        _trainer(tmp_path, name, _config(total_steps=64, checkpoint_every=10**6)).train()
    a, b = (tmp_path / n / "model.safetensors" for n in ("a", "b"))
    assert a.read_bytes() == b.read_bytes()
    tensors, meta = ckpt.read_file(a, ckpt.MODEL_FORMAT)
    for i in range(6):  # several writes in one process: each hash map has its own order
        ckpt.write_file(tmp_path / f"w{i}.safetensors", tensors, ckpt.MODEL_FORMAT, meta)
    files = {(tmp_path / f"w{i}.safetensors").read_bytes() for i in range(6)}
    assert files == {a.read_bytes()}
    got, got_meta = ckpt.read_file(tmp_path / "w0.safetensors", ckpt.MODEL_FORMAT)
    assert got_meta == meta and all(torch.equal(got[k], tensors[k]) for k in tensors)


def test_damaged_and_foreign_files_give_clear_errors(tmp_path) -> None:
    trainer = _trainer(tmp_path, "run", _config(total_steps=64, checkpoint_every=10**6))
    trainer.train()
    model = tmp_path / "run" / "model.safetensors"
    data = bytearray(model.read_bytes())
    data[-10] ^= 0xFF  # flip a byte inside the tensor data
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(bytes(data))
    with pytest.raises(GatetraceError, match="damaged"):
        ckpt.load_policy(bad)
    (tmp_path / "trunc.safetensors").write_bytes(model.read_bytes()[:100])
    with pytest.raises(GatetraceError, match="not a readable safetensors"):
        ckpt.load_policy(tmp_path / "trunc.safetensors")
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(2)}, str(tmp_path / "foreign.safetensors"))
    with pytest.raises(GatetraceError, match="neither a gatetrace model"):
        ckpt.load_policy(tmp_path / "foreign.safetensors")
    torch.save({"w": torch.zeros(2)}, tmp_path / "pickle.pt")
    with pytest.raises(GatetraceError):
        ckpt.load_policy(tmp_path / "pickle.pt")
    with pytest.raises(GatetraceError, match=r"not a gatetrace\.checkpoint"):
        trainer.load_checkpoint(model)
    # a checkpoint of another network or PPO setting names the fields (it said only 'a
    # different policy or ppo config')
    base = _config(total_steps=64, checkpoint_every=10**6)
    other = _trainer(tmp_path, "other", _config(64, 10**6, variant="ungated"))
    with pytest.raises(GatetraceError, match=r"other settings \(policy\.variant\)"):
        other.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "run"))
    regrouped = SMALL_POLICY.replace(groups={"target": [0, 4], "rest": [4, 10]})
    for changed, needle in (
        (RunConfig(regrouped, base.ppo, base.train, preset="test"), "policy.groups"),
        (RunConfig(base.policy.replace(lstm_hidden=4), base.ppo, base.train, preset="test"),
         "policy.lstm_hidden"),
        (RunConfig(base.policy, base.ppo.replace(gamma=0.9), base.train.replace(seed=4),
                   preset="test"), "seed, ppo.gamma"),
    ):  # fmt: skip
        with pytest.raises(GatetraceError, match=re.escape(f"other settings ({needle})")):
            _trainer(tmp_path, "other", changed).load_checkpoint(
                ckpt.latest_checkpoint(tmp_path / "run")
            )
    # inside a section, the entry that differs (an edited env setting, a group's range)
    env = {"preset": "default", "resolved": {"dt_s": 0.5, "time_limit_s": 60.0}}
    with_env = RunConfig(base.policy, base.ppo, base.train, env=env, preset="test")
    _trainer(tmp_path, "env_run", with_env).train()
    edited = {**env, "resolved": {**env["resolved"], "time_limit_s": 120.0}}
    moved = SMALL_POLICY.replace(groups={**TOY_GROUPS.to_dict(), "wind": [6, 8], "clock": [8, 10]})
    for changed, needle in (
        (RunConfig(base.policy, base.ppo, base.train, env=edited, preset="test"),
         "env.resolved.time_limit_s"),
        (RunConfig(moved, base.ppo, base.train, env=env, preset="test"),
         "policy.groups.clock, policy.groups.wind"),
    ):  # fmt: skip
        with pytest.raises(GatetraceError, match=re.escape(f"other settings ({needle})")):
            _trainer(tmp_path, "other", changed).load_checkpoint(
                ckpt.latest_checkpoint(tmp_path / "env_run")
            )
    # the run settings too (an edited config.json), but for those a resume may change
    _trainer(tmp_path, "run2", _config(total_steps=128, checkpoint_every=64)).train()
    latest = ckpt.latest_checkpoint(tmp_path / "run2")
    seeded = _config(total_steps=128, checkpoint_every=64)
    seeded = RunConfig(seeded.policy, seeded.ppo, seeded.train.replace(seed=4), preset="test")
    with pytest.raises(GatetraceError, match=r"other settings \(seed\)"):
        _trainer(tmp_path, "run3", seeded).load_checkpoint(latest)
    longer = _config(total_steps=512, checkpoint_every=64)
    _trainer(tmp_path, "run4", longer).load_checkpoint(latest)  # a new end: allowed


def test_tensors_that_do_not_fit_the_network_are_named(tmp_path) -> None:
    # a file of another network layout (another version's layer names, another size) said only
    # 'Error(s) in loading state_dict for GroupGatedPolicy:', the first line of torch's message
    run = tmp_path / "run"
    trainer = _trainer(tmp_path, "run", _config(total_steps=64, checkpoint_every=10**6))
    trainer.train()
    for name, fmt, prefix in (
        ("model.safetensors", ckpt.MODEL_FORMAT, ""),
        (ckpt.latest_checkpoint(run).relative_to(run), ckpt.CHECKPOINT_FORMAT, "model."),
    ):
        tensors, meta = ckpt.read_file(run / name, fmt)
        tensors[prefix + "lstm.weight_ih_l0"] = torch.zeros(3, 3)
        tensors[prefix + "head.weight"] = tensors.pop(prefix + "trunk.0.bias")
        bad = tmp_path / f"bad_{fmt}.safetensors"
        ckpt.write_file(bad, tensors, fmt, meta)
        with pytest.raises(GatetraceError) as info:
            if fmt == ckpt.MODEL_FORMAT:
                ckpt.load_policy(bad)
            else:
                _trainer(tmp_path, "fresh", _config(64, 10**6)).load_checkpoint(bad)
        message = str(info.value)
        assert "lacks trunk.0.bias" in message and "has no place for head.weight" in message
        assert "lstm.weight_ih_l0 [3, 3] in the file, [32, 16] in the network" in message


def _rewrite(src, dst, edit, *, redigest: bool = True) -> None:
    """Copy checkpoint/model ``src`` to ``dst`` with ``edit(meta)`` applied to its metadata,
    re-signed (a file written so) or not (a file damaged after writing)."""
    import json as _json

    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(src), framework="pt") as f:
        header = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    meta = _json.loads(header["meta"])
    edit(meta)
    if redigest:
        ckpt.write_file(dst, tensors, header["format"], meta)
    else:
        header["meta"] = _json.dumps(meta, sort_keys=True)
        save_file(tensors, str(dst), metadata=header)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda m: m["counters"].__setitem__("update_count", "x"), "counter 'update_count'"),
        (lambda m: m.pop("counters"), "no counters object"),
        (lambda m: m.pop("config"), "no run config object"),
        (lambda m: m.__setitem__("optimizer_param_groups", []), "optimizer_param_groups"),
        (lambda m: m["counters"].__setitem__("bc_pretrain_loss", 5), "'bc_pretrain_loss'"),
        (lambda m: m["counters"].__setitem__("wall_time", None), "counter 'wall_time'"),
        (lambda m: m["counters"].__setitem__("start_reach", 2.0), "counter 'start_reach'"),
        (lambda m: m["counters"].__setitem__("stopped_early", 1), "counter 'stopped_early'"),
        (
            lambda m: m["optimizer_param_groups"][0].__setitem__("params", [0]),
            "optimizer state does not fit",
        ),
    ],
)
def test_malformed_checkpoint_metadata_is_one_error_and_changes_nothing(
    tmp_path, edit, message
) -> None:
    run, config = tmp_path / "run", _config(total_steps=64, checkpoint_every=64)
    _trainer(tmp_path, "run", config).train()
    bad = tmp_path / "bad.safetensors"
    _rewrite(ckpt.latest_checkpoint(run), bad, edit)
    fresh = _trainer(tmp_path, "fresh", config)
    before = _params(fresh)
    with pytest.raises(GatetraceError, match=message):
        fresh.load_checkpoint(bad)
    assert all(torch.equal(before[k], v) for k, v in _params(fresh).items())
    assert fresh.update_count == 0


def test_checksum_covers_the_metadata_and_version_1_still_reads(tmp_path) -> None:
    import json as _json

    from safetensors import safe_open
    from safetensors.torch import save_file

    _trainer(tmp_path, "run", _config(total_steps=64, checkpoint_every=10**6)).train()
    model = tmp_path / "run" / "model.safetensors"

    def tweak(meta):
        meta["policy"]["variant"] = "constrained"

    _rewrite(model, tmp_path / "edited.safetensors", tweak, redigest=False)
    with pytest.raises(GatetraceError, match="tensors and metadata do not match"):
        ckpt.load_policy(tmp_path / "edited.safetensors")
    # a version-1 file (checksum over the tensors only) is read as before
    with safe_open(str(model), framework="pt") as f:
        header = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    header.update(format_version="1", sha256=ckpt._digest(tensors))
    save_file(tensors, str(tmp_path / "v1.safetensors"), metadata=header)
    policy, _ = ckpt.load_policy(tmp_path / "v1.safetensors")
    assert policy.config.variant == _json.loads(header["meta"])["policy"]["variant"]
    header.update(format_version="3")
    save_file(tensors, str(tmp_path / "v3.safetensors"), metadata=header)
    with pytest.raises(
        GatetraceError, match="format version 3, this gatetrace reads versions 1, 2"
    ):
        ckpt.load_policy(tmp_path / "v3.safetensors")


def test_a_checkpoint_of_another_device_kind_resumes_with_a_new_sampler_stream(tmp_path) -> None:
    """A CUDA generator's state is 16 bytes (seed, offset), a CPU one's 5,056: a run trained on
    a GPU (``--device cuda``) resumes on the CPU, its sampler seeded from (seed, update)."""
    from safetensors import safe_open

    config = _config()
    _trainer(tmp_path, "run", config).train()
    src = ckpt.latest_checkpoint(tmp_path / "run")
    with safe_open(str(src), framework="pt") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    _, meta = ckpt.read_file(src, ckpt.CHECKPOINT_FORMAT)
    tensors["rng.sampler"] = torch.arange(16, dtype=torch.uint8)  # as a CUDA run writes it
    meta["counters"]["sampler_device"] = "cuda"
    gpu = tmp_path / "gpu.safetensors"
    ckpt.write_file(gpu, tensors, ckpt.CHECKPOINT_FORMAT, meta)
    longer = RunConfig(config.policy, config.ppo, config.train.replace(total_steps=64 * 6))
    runs = []
    for name in ("a", "b"):
        t = _trainer(tmp_path, name, longer)
        t.load_checkpoint(gpu)
        assert t.update_count == 4
        t.train()
        runs.append(_params(t))
    assert all(torch.equal(runs[0][k], runs[1][k]) for k in runs[0])  # repeatable
    # the same device kind with a state of the wrong size is still refused
    meta["counters"]["sampler_device"] = "cpu"
    ckpt.write_file(gpu, tensors, ckpt.CHECKPOINT_FORMAT, meta)
    with pytest.raises(GatetraceError, match=r"'rng\.sampler' state has the wrong size"):
        _trainer(tmp_path, "c", config).load_checkpoint(gpu)


def test_env_mismatch_is_reported(tmp_path) -> None:
    with pytest.raises(GatetraceError, match="environments"):
        Trainer(ReachVectorEnv(5), _config(), tmp_path / "x")
    # NextStep autoreset (Gymnasium's default) would put fake transitions into the buffer
    env = ReachVectorEnv(8)
    env.metadata = {**env.metadata, "autoreset_mode": "NextStep"}
    with pytest.raises(GatetraceError, match="SameStep"):
        Trainer(env, _config(), tmp_path / "y")
    env.metadata = {}
    with pytest.raises(GatetraceError, match="SameStep"):
        Trainer(env, _config(), tmp_path / "z")
    assert not (tmp_path / "y").exists() and not (tmp_path / "z").exists()
    # a MultiDiscrete of two dimensions (it was a TypeError from int() of a row)
    env = ReachVectorEnv(8)
    env.single_action_space = gym.spaces.MultiDiscrete([[3, 3, 3], [3, 3, 3]])
    with pytest.raises(GatetraceError, match=r"action space must be MultiDiscrete\(\[3, 3, 3\]\)"):
        Trainer(env, _config(), tmp_path / "w")


@pytest.mark.parametrize(
    ("cls", "changes", "needle"),
    [
        (PPOConfig, {"value_clip": "false"}, "ppo value_clip must be true or false, got 'false'"),
        (PPOConfig, {"normalize_advantages": 0}, "ppo normalize_advantages must be true or false"),
        (PPOConfig, {"gamma": "0.99"}, "ppo gamma must be a number, got '0.99'"),
        (TrainConfig, {"export_onnx": "false"}, "train export_onnx must be true or false"),
        (TrainConfig, {"curriculum": "no"}, "train curriculum must be true or false"),
        (TrainConfig, {"curriculum_start": None}, "train curriculum_start must be a number"),
        (TrainConfig, {"success_threshold": "0.9"}, "train success_threshold must be a number"),
    ],
)
def test_configs_built_directly_check_their_types(cls, changes, needle) -> None:
    # (a string or a number for a flag was taken as true, a string number a TypeError)
    with pytest.raises(GatetraceError, match=re.escape(needle)):
        cls(**changes)


def test_numpy_numbers_are_taken_as_python_numbers(tmp_path) -> None:
    # (np.int64 counts were refused; a np.float32 was written to config.json as a string,
    # which the resume then refused)
    policy = SMALL_POLICY.replace(lstm_hidden=np.int64(8), input_gain={"goal": np.float32(2)})
    ppo = SMALL_PPO.replace(gamma=np.float32(0.98), num_epoch=np.int64(2))
    train = _config().train.replace(seed=np.int64(5), success_threshold=np.float32(0.9))
    config = RunConfig(policy, ppo, train, preset="test")
    data = json.loads(json.dumps(config.to_dict()))  # plain JSON, no default= needed
    assert RunConfig.from_dict(data) == config
    assert type(config.train.seed) is int and type(config.ppo.gamma) is float
    assert type(config.policy.lstm_hidden) is int
    assert type(config.policy.input_gain["goal"]) is float


def test_ppo_config_errors_name_the_field() -> None:
    with pytest.raises(GatetraceError, match="sequence_length"):
        PPOConfig(time_horizon=64, sequence_length=48)
    with pytest.raises(GatetraceError, match="batch_size"):
        PPOConfig(batch_size=1000)
    with pytest.raises(GatetraceError, match="lambd"):
        PPOConfig(lambd=1.5)
    with pytest.raises(GatetraceError, match="total_steps"):
        TrainConfig(total_steps=0)
    paper = ppo_preset("paper")
    assert (paper.batch_size, paper.buffer_size, paper.learning_rate, paper.beta) == (
        1024, 10240, 3e-4, 5e-3)  # fmt: skip
    assert (paper.epsilon, paper.lambd, paper.num_epoch, paper.time_horizon) == (0.2, 0.95, 3, 64)
    assert (paper.gamma, paper.sequence_length, paper.num_envs) == (0.99, 64, 160)


def test_convergence_episode_counts() -> None:
    # outcomes F F S S S S S S S S: cumulative rates 0, 0, 1/3, 2/4, …, 8/10 = 0.8
    outcomes = np.array([0, 0, 1, 1, 1, 1, 1, 1, 1, 1], dtype=bool)
    # above 0.5 from episode 5 on (3/5 = 0.6; at episode 4 it is 2/4 = 0.5, not above)
    assert cumulative_convergence_episode(outcomes, 0.5) == 5
    assert cumulative_convergence_episode(outcomes, 0.9) is None
    # rolling window 3 reaches 1.0 first over episodes 3–5
    assert rolling_convergence_episode(outcomes, 3, 1.0) == 5
    assert rolling_convergence_episode(outcomes[:2], 3, 0.5) is None


#: The env step (of 8 envs, 8 steps per update) during the 2nd update's rollout.
_SECOND_ROLLOUT = 8 + 3


def _sigterm() -> None:
    os.kill(os.getpid(), signal.SIGTERM)


def _env_acting_at(call: int, act: Callable[[], None]) -> type[ReachVectorEnv]:
    """A ``ReachVectorEnv`` class that runs ``act()`` at its ``call``-th step (counted over
    all its instances)."""

    class ActingEnv(ReachVectorEnv):
        calls = 0

        def step(self, actions):
            ActingEnv.calls += 1
            if ActingEnv.calls == call:
                act()
            return super().step(actions)

    return ActingEnv


def test_sigterm_stops_after_the_update_and_resume_finishes(tmp_path) -> None:

    SignallingEnv = _env_acting_at(_SECOND_ROLLOUT, _sigterm)
    config = _config(checkpoint_every=10**6)
    summary = Trainer(SignallingEnv(8), config, tmp_path / "run").train()
    assert summary["interrupted"] and summary["updates"] == 2
    assert not (tmp_path / "run" / "model.safetensors").exists()
    resumed = _trainer(tmp_path, "run", config)
    resumed.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "run"))
    final = resumed.train()
    assert not final["interrupted"] and final["updates"] == 4
    assert (tmp_path / "run" / "model.safetensors").is_file()


def test_a_stopped_trainer_trained_again_continues_as_a_resume_does(tmp_path) -> None:
    import shutil

    SignallingEnv = _env_acting_at(_SECOND_ROLLOUT, _sigterm)
    config = _config(checkpoint_every=10**6)
    trainer = Trainer(SignallingEnv(8), config, tmp_path / "run")
    assert trainer.train()["interrupted"]
    shutil.copytree(tmp_path / "run", tmp_path / "resumed")
    resumed = _trainer(tmp_path, "resumed", config)
    resumed.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "resumed"))
    resumed.train()
    assert not trainer.train()["interrupted"]  # the same trainer, on from its stop
    pa, pb = _params(trainer), _params(resumed)
    assert all(torch.equal(pa[k], pb[k]) for k in pa)
    # (the rows before the stop were dropped: metrics.csv began at the second piece's)
    steps = [[r["step"] for r in csv.DictReader(open(tmp_path / n / "metrics.csv"))]
             for n in ("run", "resumed")]  # fmt: skip
    assert steps[0] == steps[1] == ["64", "128", "192", "256"]


def test_an_error_during_training_closes_the_tensorboard_writer(tmp_path) -> None:
    def fall_over() -> None:
        raise RuntimeError("the simulator fell over")

    FailingEnv = _env_acting_at(_SECOND_ROLLOUT, fall_over)
    trainer = Trainer(FailingEnv(8), _config(checkpoint_every=10**6), tmp_path / "run")
    with pytest.raises(RuntimeError, match="fell over"):
        trainer.train()
    assert trainer.metrics.tb.all_writers is None  # closed (open, it maps its log folder)


def test_a_signal_during_the_last_update_still_finishes_the_run(tmp_path) -> None:
    # (the run had done all its steps but was marked interrupted: no model until a resume)

    config = _config(checkpoint_every=10**6)
    _trainer(tmp_path, "whole", config).train()

    SignallingEnv = _env_acting_at(8 * 3 + 3, _sigterm)  # during the 4th (last) update's rollout
    trainer = Trainer(SignallingEnv(8), config, tmp_path / "run")
    summary = trainer.train()
    assert not summary["interrupted"] and summary["updates"] == 4
    assert trainer.stop_requested  # (for the command, which then stops as asked)
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["interrupted"] is False
    model = (tmp_path / "run" / "model.safetensors").read_bytes()
    assert model == (tmp_path / "whole" / "model.safetensors").read_bytes()


def test_trainer_keeps_torch_at_the_requested_thread_count() -> None:
    """numba's pool start resets OpenMP's thread count; the trainer must still use `threads`.

    Runs in a fresh interpreter: numba starts its pool once per process.
    """
    import os
    import subprocess
    import sys

    code = (
        "import numba, torch\n"
        "from gatetrace.env import UrbanDroneVectorEnv, env_preset\n"
        "from gatetrace.policy import policy_preset\n"
        "from gatetrace.train.config import PPOConfig, RunConfig, TrainConfig\n"
        "from gatetrace.train.trainer import Trainer\n"
        "import tempfile\n"
        "ppo = PPOConfig(buffer_size=256, batch_size=128, time_horizon=32, sequence_length=16)\n"
        "train = TrainConfig(total_steps=256, threads=1, checkpoint_interval=10**9,"
        " export_onnx=False)\n"
        "env = UrbanDroneVectorEnv(8, config=env_preset('small'), autoreset_mode='SameStep')\n"
        "trainer = Trainer(env, RunConfig(policy_preset('cpu'), ppo, train),"
        " tempfile.mkdtemp())\n"
        "trainer.train()\n"
        "print(torch.get_num_threads(), numba.get_num_threads())\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "NUMBA_NUM_THREADS": "2"},
    )
    assert out.stdout.split()[-2:] == ["1", "1"], out.stdout + out.stderr


def test_stepping_an_env_keeps_the_callers_torch_thread_count() -> None:
    """A caller that set torch to one thread and then stepped an env found it on two: the env's
    first parallel kernel started numba's pool, which reset OpenMP's count. The env now starts
    the pool when it is made, keeping torch's count. A fresh interpreter: one pool per process.
    """
    import os
    import subprocess
    import sys

    code = (
        "import torch\n"
        "torch.set_num_threads(1)\n"
        "from gatetrace.env import UrbanDroneEnv\n"
        "env = UrbanDroneEnv('small')\n"
        "print(torch.get_num_threads())\n"  # (torch asked once before the pool starts)
        "env.reset(seed=0)\n"
        "print(torch.get_num_threads())\n"
        "env.step(env.action_space.sample())\n"
        "print(torch.get_num_threads())\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True,
        env={**os.environ, "NUMBA_NUM_THREADS": "2"},
    )  # fmt: skip
    assert out.stdout.split()[-3:] == ["1", "1", "1"], out.stdout + out.stderr


def test_precision_setting_is_checked() -> None:
    with pytest.raises(GatetraceError, match="precision must be 'float32' or 'bfloat16'"):
        TrainConfig(precision="float16")


BF16 = torch.ops.mkldnn._is_mkldnn_bf16_supported()


@pytest.mark.skipif(not BF16, reason="this CPU has no bfloat16 matrix instructions")
def test_bfloat16_training_tracks_float32(tmp_path) -> None:
    """bfloat16 products (autocast), float32 everything else: outputs and gradients stay close."""
    from gatetrace.policy import GroupGatedPolicy

    torch.manual_seed(0)
    net = GroupGatedPolicy(policy_preset("cpu"))
    obs = torch.randn(16, 8, 16)
    starts = (torch.rand(16, 8) < 0.2).float()
    grads, outs = [], []
    for low in (False, True):
        net.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=low):
            out = net(obs, net.initial_state(8), starts)
        assert out.logits.dtype == out.value.dtype == out.gates.dtype == torch.float32
        (out.logits.square().sum() + out.value.square().sum()).backward()
        outs.append(out.value.detach())
        grads.append(torch.cat([p.grad.flatten() for p in net.parameters()]))
    torch.testing.assert_close(outs[1], outs[0], atol=0.05, rtol=0.05)
    rel = float((grads[1] - grads[0]).norm() / grads[0].norm())
    assert rel < 0.05, rel
    # a bfloat16 run trains and records its precision
    config = _config()
    config = RunConfig(config.policy, config.ppo, config.train.replace(precision="bfloat16"))
    trainer = Trainer(ReachVectorEnv(config.ppo.num_envs), config, tmp_path / "bf16")
    summary = trainer.train()
    assert summary["updates"] == 4
    stored = json.loads((tmp_path / "bf16" / "config.json").read_text())
    assert stored["train"]["precision"] == "bfloat16"


@pytest.mark.skipif(not BF16, reason="this CPU has no bfloat16 matrix instructions")
@pytest.mark.parametrize("variant", ["constrained", "unconstrained"])
def test_bfloat16_autocast_keeps_the_front_in_float32(variant) -> None:
    """Under bfloat16 autocast the group encoders, the gate and the raw-observation branch run
    in float32: the gates, shares and weights and their parameters' gradients from a given
    upstream gradient are the float32 ones exactly, while the deep layers do run in bfloat16."""
    from gatetrace.policy import GroupGatedPolicy

    torch.manual_seed(1)
    net = GroupGatedPolicy(policy_preset("cpu").replace(variant=variant))
    obs = torch.randn(32, 16)
    upstream = torch.randn(32, net.encoder.embed_dim)
    raw: list[torch.Tensor] = []
    net.raw_branch.register_forward_hook(lambda module, args, out: raw.append(out.detach()))
    results = []
    for low in (False, True):
        net.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=low):
            fused, gates, shares, weights = net._front(obs)
            z, *_ = net.encoder(obs)
        (z * upstream).sum().backward()
        grads = [p.grad.clone() for p in net.encoder.parameters()]
        results.append((fused.float(), gates, shares, weights, z, raw[-1], grads))
    (fused32, *exact32, grads32), (fused16, *exact16, grads16) = results
    for a, b in zip(exact32, exact16, strict=True):
        assert b.dtype == torch.float32
        assert torch.equal(a, b)
    for a, b in zip(grads32, grads16, strict=True):
        assert torch.equal(a, b)
    assert not torch.equal(fused32, fused16)  # the fusion layer itself ran in bfloat16
    torch.testing.assert_close(fused16, fused32, atol=0.05, rtol=0.05)
    if variant == "constrained":
        torch.testing.assert_close(weights.sum(-1), torch.ones(32))


class _ReachWithCurriculum(ReachVectorEnv):
    """The toy env with the start-curriculum hook (it only records the levels it is given)."""

    def __init__(self, n: int) -> None:
        super().__init__(n, radius=0.5)
        self.levels: list[float] = []

    def set_start_reach(self, reach: float) -> None:
        self.levels.append(reach)


def test_start_curriculum_moves_on_and_resumes(tmp_path) -> None:
    config = _config(total_steps=64 * 40, checkpoint_every=64 * 20)
    train = config.train.replace(
        curriculum=True, curriculum_start=0.5, curriculum_step=0.25, curriculum_threshold=0.0,
        rolling_window=5,
    )  # fmt: skip
    config = RunConfig(config.policy, config.ppo, train)
    env = _ReachWithCurriculum(config.ppo.num_envs)
    summary = Trainer(env, config, tmp_path / "run").train()
    assert env.levels[0] == 0.5 and 0.75 in env.levels and env.levels[-1] == 1.0
    assert summary["start_reach"] == 1.0 and summary["full_reach_episode"] > 0
    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert (
        float(rows[0]["Curriculum/Start Reach"]) < 1.0 <= float(rows[-1]["Curriculum/Start Reach"])
    )
    # a run resumed from the middle checkpoint goes on from the stored reach
    resumed_env = _ReachWithCurriculum(config.ppo.num_envs)
    resumed = Trainer(resumed_env, config, tmp_path / "run")
    resumed.load_checkpoint(sorted((tmp_path / "run" / "checkpoints").glob("*.safetensors"))[0])
    resumed._start_segment()
    assert resumed_env.levels[-1] == resumed.reach
    # an env without the hook is refused
    with pytest.raises(GatetraceError, match="needs an env with set_start_reach"):
        Trainer(ReachVectorEnv(config.ppo.num_envs), config, tmp_path / "other")


def test_an_eval_env_that_cannot_evaluate_is_refused_at_the_start(tmp_path) -> None:
    c = _config()
    config = RunConfig(c.policy, c.ppo, c.train.replace(eval_episodes=6), preset="test")
    # (one of other spaces failed at the first metrics row, after the training up to it)
    other = ReachVectorEnv(6)
    other.single_action_space = gym.spaces.MultiDiscrete([2, 2, 2])
    with pytest.raises(GatetraceError, match=r"the eval env's action space must be"):
        Trainer(ReachVectorEnv(8), config, tmp_path / "a", eval_env=other)
    # (one given without eval_episodes was ignored without a word)
    with pytest.raises(GatetraceError, match="an eval_env was given but train eval_episodes is 0"):
        Trainer(ReachVectorEnv(8), c, tmp_path / "b", eval_env=ReachVectorEnv(6))
    # (its resets moved the training episodes on, under the observations the rollout held)
    same = RunConfig(c.policy, c.ppo, c.train.replace(eval_episodes=8), preset="test")
    env = ReachVectorEnv(8)
    for eval_env in (env, gym.wrappers.vector.RecordEpisodeStatistics(env)):
        with pytest.raises(GatetraceError, match=r"^the eval_env is the training env itself"):
            Trainer(env, same, tmp_path / "c", eval_env=eval_env)


def test_greedy_evaluation_is_logged_repeatable_and_can_stop_the_run(tmp_path) -> None:
    c = _config(total_steps=64 * 6)
    config = RunConfig(c.policy, c.ppo, c.train.replace(eval_episodes=6), preset="test")
    trainer = Trainer(ReachVectorEnv(8), config, tmp_path / "ev", eval_env=ReachVectorEnv(6))
    a, b = trainer.evaluate(), trainer.evaluate()
    assert a == b and 0.0 <= a <= 1.0  # the same episodes, greedy actions: the same rate
    summary = trainer.train()
    rows = list(csv.DictReader(open(tmp_path / "ev" / "metrics.csv")))
    assert all(float(r["Eval/Success Rate"]) in {k / 6 for k in range(7)} for r in rows)
    assert summary["eval_success_rate"] == float(rows[-1]["Eval/Success Rate"])
    # evaluating does not disturb training: the same weights as a run without it
    plain = Trainer(ReachVectorEnv(8), c, tmp_path / "plain")
    plain.train()
    pe, pp = _params(trainer), _params(plain)
    assert all(torch.equal(pe[k], pp[k]) for k in pe)
    # thresholds of 0: the first evaluation reaches both, and the run stops after one row
    stop = RunConfig(
        c.policy, c.ppo,
        c.train.replace(eval_episodes=6, stop_at_eval=0.0, success_threshold=0.0),
    )  # fmt: skip
    s = Trainer(ReachVectorEnv(8), stop, tmp_path / "stop", eval_env=ReachVectorEnv(6)).train()
    assert s["stopped_early"] and s["updates"] == 1
    assert s["eval_reached_threshold"]["env_steps"] == 64
    assert s["eval_reached_threshold"]["episodes"] == s["episodes"]
    with pytest.raises(GatetraceError, match="give an eval_env with that many"):
        Trainer(ReachVectorEnv(8), config, tmp_path / "x")
    with pytest.raises(GatetraceError, match="stop_at_eval needs eval_episodes"):
        c.train.replace(stop_at_eval=0.9)


def test_a_run_that_stopped_early_stays_stopped_when_resumed(tmp_path) -> None:
    c = _config(total_steps=64 * 6)
    config = RunConfig(
        c.policy, c.ppo, c.train.replace(stop_at_rolling=0.0, rolling_window=5), preset="test"
    )
    first = _trainer(tmp_path, "run", config)
    summary = first.train()
    assert summary["stopped_early"] and summary["env_steps"] < 64 * 6
    model = (tmp_path / "run" / "model.safetensors").read_bytes()
    again = _trainer(tmp_path, "run", config)
    again.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "run"))
    resumed = again.train()
    # no further update: the same counters and the same model file
    assert resumed["stopped_early"]
    assert (resumed["updates"], resumed["env_steps"]) == (summary["updates"], summary["env_steps"])
    assert (tmp_path / "run" / "model.safetensors").read_bytes() == model
    # with a new end (train --resume --total-steps): no further update either, the same
    # weights, and the model file records the new end, as config.json does
    later = RunConfig(config.policy, config.ppo, config.train.replace(total_steps=64 * 12),
                      preset="test")  # fmt: skip
    before = _params(again)
    moved = _trainer(tmp_path, "run", later)
    moved.load_checkpoint(ckpt.latest_checkpoint(tmp_path / "run"))
    resumed = moved.train()
    assert resumed["stopped_early"] and resumed["env_steps"] == summary["env_steps"]
    policy, _ = ckpt.load_policy(tmp_path / "run")
    assert all(torch.equal(v, before[k]) for k, v in policy.state_dict().items())
    run = ckpt.recorded_run(tmp_path / "run" / "model.safetensors")
    assert run is not None and run["train"]["total_steps"] == 64 * 12


def test_a_non_finite_reward_stops_the_run_with_one_error(tmp_path) -> None:
    class NanRewardEnv(ReachVectorEnv):
        calls = 0

        def step(self, actions):
            obs, reward, terminated, truncated, infos = super().step(actions)
            NanRewardEnv.calls += 1
            if NanRewardEnv.calls == 8 * 2 + 3:  # in the 3rd update, after the first checkpoint
                reward[5] = np.nan
            return obs, reward, terminated, truncated, infos

    config = _config()
    trainer = Trainer(NanRewardEnv(8), config, tmp_path / "run")
    with pytest.raises(GatetraceError, match=r"non-finite reward \(nan\) for environment 5"):
        trainer.train()
    assert all(bool(torch.isfinite(p).all()) for p in trainer.policy.parameters())
    assert not (tmp_path / "run" / "model.safetensors").exists()
    assert ckpt.latest_checkpoint(tmp_path / "run").name == "ckpt_0000002.safetensors"


def test_a_reward_beyond_float32_is_named_as_such_not_as_an_inf(tmp_path) -> None:
    # (the trainer casts rewards to float32: a finite 1e40 was named "a non-finite reward (inf)")
    class BigRewardEnv(ReachVectorEnv):
        def step(self, actions):
            obs, reward, terminated, truncated, infos = super().step(actions)
            reward = reward.astype(np.float64)
            reward[2] = 1e40
            return obs, reward, terminated, truncated, infos

    trainer = Trainer(BigRewardEnv(8), _config(), tmp_path / "run")
    with pytest.raises(
        GatetraceError,
        match=r"a reward \(1e\+40\) beyond float32's range .* for environment 2 at env step 0",
    ):
        trainer.train()


def test_a_non_finite_final_observation_names_its_environment(tmp_path) -> None:
    class NanFinalEnv(ReachVectorEnv):
        calls = 0

        def step(self, actions):
            obs, reward, terminated, truncated, infos = super().step(actions)
            NanFinalEnv.calls += 1
            if NanFinalEnv.calls == 8 * 2 + 3:  # drone 5 alone hits its time limit here
                terminated[:], truncated[:] = False, False
                truncated[5] = True
                infos["final_obs"][5] = np.nan
            return obs, reward, terminated, truncated, infos

    # (it was the policy's 'first at index (0, 0)': the row among the time-limited drones)
    trainer = Trainer(NanFinalEnv(8), _config(), tmp_path / "run")
    with pytest.raises(GatetraceError, match=r"environment 5's .* row 5, entry \d+ .* not finite"):
        trainer.train()
    assert not (tmp_path / "run" / "model.safetensors").exists()


def test_a_new_run_into_a_folder_with_a_runs_checkpoints_is_refused(tmp_path) -> None:
    run, config = tmp_path / "run", _config(total_steps=64, checkpoint_every=64)
    _trainer(tmp_path, "run", config).train()
    before = {f: f.read_bytes() for f in run.rglob("*") if f.is_file()}
    # (it wrote its own checkpoints beside them, and a resume took the newest by number: the
    # other run's, or this one's written over the other's of the same number)
    again = _trainer(tmp_path, "run", _config(total_steps=128, checkpoint_every=64))
    with pytest.raises(GatetraceError, match=r"holds a run's checkpoints \(the newest ckpt_0+1\."):
        again.train()
    assert {f: f.read_bytes() for f in run.rglob("*") if f.is_file()} == before


def test_a_finished_run_resumed_trains_no_further_and_claims_no_rate(tmp_path) -> None:
    run, config = tmp_path / "run", _config(total_steps=64, checkpoint_every=64)
    first = _trainer(tmp_path, "run", config).train()
    files = {n: (run / n).read_bytes() for n in ("metrics.csv", "model.safetensors")}
    again = _trainer(tmp_path, "run", config)
    again.load_checkpoint(ckpt.latest_checkpoint(run))
    second = again.train()
    assert {n: (run / n).read_bytes() for n in files} == files
    assert first["steps_per_second_last_piece"] > 0
    # (it was 0.0 steps per second, in summary.json too: a piece that trained no step)
    assert second["steps_per_second_last_piece"] is None
    stored = json.loads((run / "summary.json").read_text())
    assert stored["steps_per_second_last_piece"] is None
    del first["steps_per_second_last_piece"], second["steps_per_second_last_piece"]
    first["wall_time_s"] = second["wall_time_s"] = None  # (the resume's own second or so)
    assert second == first


def test_a_time_limit_without_a_final_observation_is_one_error(tmp_path) -> None:
    class NoFinalEnv(ReachVectorEnv):
        def step(self, actions):
            obs, reward, terminated, truncated, infos = super().step(actions)
            del infos["final_obs"]
            return obs, reward, terminated, truncated, infos

    # (the truncated episodes' last reward was left unbootstrapped without a word: the time
    # limit taken for a terminal state)
    trainer = Trainer(NoFinalEnv(8, max_steps=3), _config(), tmp_path / "run")
    with pytest.raises(GatetraceError, match=r"environment \d+'s episode by a time limit .* at "
                       r"env step 16 but gave no info\['final_obs'\]"):  # fmt: skip
        trainer.train()
    assert not (tmp_path / "run" / "model.safetensors").exists()


def _row5(value) -> np.ndarray:
    """Gymnasium's SameStep final_obs: an object array of rows, ``value`` in row 5, else None."""
    rows = np.empty(8, dtype=object)
    rows[5] = value
    return rows


@pytest.mark.parametrize(
    ("final_obs", "needle"),
    [
        (np.zeros((8, 11), np.float32), r"has shape \(8, 11\), not \(8, 10\)"),
        (np.zeros(10, np.float32), r"has shape \(10,\), not \(8, 10\)"),  # one env's
        (np.zeros((4, 10), np.float32), r"has shape \(4, 10\), not \(8, 10\)"),
        (np.full((8, 10), "0.5"), r"holds <U3 values, not numbers"),
        (_row5(np.zeros(9, np.float32)), r"row 5 has shape \(9,\), not \(10,\)"),
        (_row5(None), r"row 5 is None"),
        (_row5(np.array(["a"] * 10)), r"row 5 holds <U1 values, not numbers"),
        ([np.zeros(10)] * 4, r"\(list\) has no row 5"),
        (np.full((8, 10), 1e39), r"row 5, entry 0 \(group 'goal', .* is 1e\+39, beyond float32"),
        (_row5(np.r_[np.zeros(9), np.inf]), r"row 5, entry 9 \(group 'clock', .* not finite \(inf"),
    ],
)
def test_a_wrong_final_observation_names_its_environment_step_and_shape(
    tmp_path, final_obs, needle
) -> None:
    class WrongFinalEnv(ReachVectorEnv):
        calls = 0

        def step(self, actions):
            obs, reward, terminated, truncated, infos = super().step(actions)
            WrongFinalEnv.calls += 1
            if WrongFinalEnv.calls == 3:  # drone 5 alone hits its time limit here
                terminated[:], truncated[:] = False, False
                truncated[5] = True
                infos["final_obs"] = final_obs
            return obs, reward, terminated, truncated, infos

    # (it was the network's shape error of a one-row batch, an IndexError, a ValueError of a
    # string, or a "non-finite final observation" for None and for 1e39)
    trainer = Trainer(WrongFinalEnv(8), _config(), tmp_path / "run")
    head = r"^the env cut environment 5's episode by a time limit \(truncated\) at env step 16 "
    with pytest.raises(GatetraceError, match=head + r"but its info\['final_obs'\] " + needle):
        trainer.train()
    assert not (tmp_path / "run" / "model.safetensors").exists()


def test_gymnasiums_final_obs_rows_bootstrap_the_time_limited_episodes(tmp_path) -> None:
    trainer = _trainer(tmp_path, "run")
    trainer._start_segment()
    rows = np.arange(20, dtype=np.float64).reshape(2, 10) / 20
    cut = np.zeros(8, dtype=bool)
    cut[[2, 6]] = True
    objects = np.empty(8, dtype=object)
    objects[2], objects[6] = rows
    with torch.no_grad():
        stacked = np.zeros((8, 10))
        stacked[[2, 6]] = rows
        want = trainer._final_values(stacked, cut, 0)
        got = trainer._final_values(objects, cut, 0)
    assert torch.equal(got, want) and bool((want[cut] != 0).all()) and not want[~cut].any()


def _flags_env(flags: Callable[[np.ndarray, np.ndarray], tuple]) -> type[ReachVectorEnv]:
    """A ``ReachVectorEnv`` class whose 3rd step returns ``flags(terminated, truncated)``."""

    class FlagsEnv(ReachVectorEnv):
        calls = 0

        def step(self, actions):
            obs, reward, terminated, truncated, infos = super().step(actions)
            FlagsEnv.calls += 1
            if FlagsEnv.calls == 3:
                terminated, truncated = flags(terminated, truncated)
            return obs, reward, terminated, truncated, infos

    return FlagsEnv


@pytest.mark.parametrize(
    ("flags", "shapes"),
    [
        (lambda te, tr: (np.ones(1, bool), tr), r"\(1,\) and \(8,\)"),
        (lambda te, tr: (te, np.True_), r"\(8,\) and \(\)"),
        (lambda te, tr: (te[:7], tr), r"\(7,\) and \(8,\)"),
        (lambda te, tr: (te[:, None], tr), r"\(8, 1\) and \(8,\)"),
    ],
)
def test_end_flags_of_another_shape_are_one_error(tmp_path, flags, shapes) -> None:
    # (a single flag, or (1,), was broadcast: every sub-env's episode taken for ended, its
    # recurrent state reset, while the env flew on; another length numpy's or torch's error)
    trainer = Trainer(_flags_env(flags)(8), _config(), tmp_path / "run")
    with pytest.raises(GatetraceError, match=r"^the env returned terminated and truncated flags "
                       rf"of shapes {shapes} at env step 16; .* shape \(8,\)$"):  # fmt: skip
        trainer.train()
    c = _config()
    config = RunConfig(c.policy, c.ppo, c.train.replace(eval_episodes=8), preset="test")
    evaluated = Trainer(ReachVectorEnv(8), config, tmp_path / "ev", eval_env=_flags_env(flags)(8))
    with pytest.raises(GatetraceError, match=rf"{shapes} at step 2 of the greedy evaluation"):
        evaluated.evaluate()


def test_a_multidiscrete_start_offset_is_added_to_the_actions(tmp_path) -> None:
    class Shifted(ReachVectorEnv):  # the same task, its actions written −1, 0, +1
        def __init__(self, n: int) -> None:
            super().__init__(n)
            self.single_action_space = gym.spaces.MultiDiscrete([3, 3, 3], start=[-1, -1, -1])
            self.action_space = gym.vector.utils.batch_space(self.single_action_space, n)

        def step(self, actions):
            assert self.action_space.contains(np.asarray(actions, dtype=np.int64))
            return super().step(np.asarray(actions) + 1)

    # (the trainer sent the indices 0, 1, 2, as if the start were 0: another task)
    c = _config(total_steps=128)
    config = RunConfig(c.policy, c.ppo, c.train.replace(eval_episodes=4), preset="test")
    plain = Trainer(ReachVectorEnv(8), config, tmp_path / "a", eval_env=ReachVectorEnv(4))
    shifted = Trainer(Shifted(8), config, tmp_path / "b", eval_env=Shifted(4))
    a, b = plain.train(), shifted.train()
    assert (a["episodes"], a["eval_success_rate"]) == (b["episodes"], b["eval_success_rate"])
    pa, pb = _params(plain), _params(shifted)
    assert all(torch.equal(pa[k], pb[k]) for k in pa)


def test_a_vector_reward_is_one_error_naming_its_shape(tmp_path) -> None:
    class VectorRewardEnv(ReachVectorEnv):  # a multi-objective env: rewards [N, 2]
        def step(self, actions):
            obs, reward, terminated, truncated, infos = super().step(actions)
            return obs, np.stack([reward, -reward], axis=1), terminated, truncated, infos

    trainer = Trainer(VectorRewardEnv(8), _config(), tmp_path / "run")
    with pytest.raises(GatetraceError, match=r"rewards of shape \(8, 2\).*\(8,\)"):
        trainer.train()
    assert ckpt.latest_checkpoint(tmp_path / "run") is None


def test_critic_warmup_trains_only_the_value_head_then_ends(tmp_path) -> None:
    base = _config()
    config = RunConfig(
        SMALL_POLICY.replace(detach_critic=True), SMALL_PPO.replace(critic_warmup_steps=64),
        base.train, preset="test",
    )  # fmt: skip
    t = _trainer(tmp_path, "warm", config)
    t._start_segment()
    before = _params(t)
    t.collect()
    t.update()  # the first 64 env steps: warm-up
    after = _params(t)
    head = {k for k in before if k.startswith("value_head.")}
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and changed <= head  # the value head learned, nothing else moved
    t.env_steps += SMALL_PPO.buffer_size  # as the training loop counts
    t.collect()
    t.update()
    assert any(not torch.equal(after[k], v) for k, v in _params(t).items() if k not in head)
    with pytest.raises(GatetraceError, match="critic_warmup_steps"):
        PPOConfig(critic_warmup_steps=-1)


class _Reach2(gym.Env):
    """Ends after two steps, successful every other episode; the success is in the ending
    step's info, which Gymnasium's SameStep vector envs move into ``final_info``."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (10,), np.float32)
    action_space = gym.spaces.MultiDiscrete([3, 3, 3])

    def __init__(self) -> None:
        self.t, self.episode = 0, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(10, np.float32), {}

    def step(self, action):
        self.t += 1
        end = self.t >= 2
        ok = end and self.episode % 2 == 0
        self.episode += end
        return np.zeros(10, np.float32), float(ok), end, False, {"is_success": ok}


def test_successes_are_counted_with_gymnasiums_own_same_step_vector_env(tmp_path) -> None:
    n = SMALL_PPO.num_envs
    env = gym.vector.SyncVectorEnv([_Reach2] * n, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    trainer = Trainer(env, _config(total_steps=64, checkpoint_every=10**6), tmp_path / "run")
    trainer.train()
    outcomes = trainer.tracker.outcomes
    assert len(outcomes) == 64 // 2  # every episode is two steps
    assert outcomes.sum() == len(outcomes) // 2  # every other one succeeded, none lost


class _Split2(_Reach2):
    """_Reach2 whose every step pays 1 = 0.25 ("a b") + 0.75 ("c"), named by the env."""

    reward_components = ("a_b", "c")

    def step(self, action):
        obs, _, end, cut, info = super().step(action)
        return obs, 1.0, end, cut, {**info, "reward_components": np.array([0.25, 0.75])}


def test_component_returns_of_gymnasiums_vector_env_are_the_ending_steps_too(tmp_path) -> None:
    # the sub-envs' names, through a wrapper; the ending step's components come from
    # final_info (the top-level info of an ending sub-env is its reset's, which has none)
    n = SMALL_PPO.num_envs
    env = gym.vector.SyncVectorEnv(
        [lambda: gym.wrappers.PassiveEnvChecker(_Split2())] * n,
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    Trainer(env, _config(total_steps=64, checkpoint_every=10**6), tmp_path / "run").train()
    (row,) = csv.DictReader(open(tmp_path / "run" / "metrics.csv"))
    # every episode is two steps: returns 2 = 0.5 + 1.5
    assert float(row["Environment/Cumulative Reward"]) == 2.0
    assert (float(row["Reward/A B"]), float(row["Reward/C"])) == (0.5, 1.5)


def test_an_env_that_names_no_components_or_gives_none_logs_none(tmp_path) -> None:
    class Unnamed(ReachVectorEnv):  # components in the info, but no names for them
        def step(self, actions):
            obs, reward, terminated, truncated, infos = super().step(actions)
            comps = np.stack([reward, -reward], axis=1)
            return obs, reward, terminated, truncated, {**infos, "reward_components": comps}

    class NamedOnly(ReachVectorEnv):  # names, but no components in the info
        reward_components = ("progress",)

    for env in (ReachVectorEnv(8), Unnamed(8), NamedOnly(8)):
        run = tmp_path / type(env).__name__
        Trainer(env, _config(total_steps=64, checkpoint_every=10**6), run).train()
        header = next(csv.reader(open(run / "metrics.csv")))
        assert not [c for c in header if c.startswith("Reward/")], (run.name, header)


@pytest.mark.parametrize(
    "names, comps, needle",
    [
        (("a", "b"), lambda r: np.stack([r, r, r], axis=1), r"must be \[8, 2\] numbers.*a, b.*"
         r"got shape \(8, 3\)"),
        (("a",), lambda r: r, r"must be \[8, 1\] numbers.*got shape \(8,\) of float32"),
        (("a",), lambda r: np.full((8, 1), "x"), r"got shape \(8, 1\) of <U1"),
        (("a", "a"), None, r"reward_components must name .* \('a', 'a'\).*Reward/A"),
        ("ab", None, r"reward_components must name .*got 'ab'"),
    ],
)  # fmt: skip
def test_reward_components_of_another_shape_or_names_are_one_error(
    tmp_path, names, comps, needle
) -> None:
    class Components(ReachVectorEnv):
        reward_components = names

        def step(self, actions):
            obs, reward, terminated, truncated, infos = super().step(actions)
            return obs, reward, terminated, truncated, {**infos, "reward_components": comps(reward)}

    with pytest.raises(GatetraceError, match=needle):
        Trainer(Components(8), _config(), tmp_path / "run").train()
    assert ckpt.latest_checkpoint(tmp_path / "run") is None


def test_components_that_come_and_go_or_miss_a_sub_env_are_one_error(tmp_path) -> None:
    class Sometimes(ReachVectorEnv):
        reward_components = ("all",)
        calls = 0

        def step(self, actions):
            obs, reward, terminated, truncated, infos = super().step(actions)
            self.calls += 1
            if self.calls < 3:
                infos = {**infos, "reward_components": reward[:, None]}
            return obs, reward, terminated, truncated, infos

    class Masked(Sometimes):  # Gymnasium's mask says sub-env 5 gave none
        def step(self, actions):
            obs, reward, terminated, truncated, infos = super().step(actions)
            mask = np.arange(self.num_envs) != 5
            infos = {**infos, "reward_components": reward[:, None], "_reward_components": mask}
            return obs, reward, terminated, truncated, infos

    with pytest.raises(GatetraceError, match=r"at its first step but none at env step 16"):
        Trainer(Sometimes(8), _config(), tmp_path / "a").train()
    with pytest.raises(GatetraceError, match=r"sub-env 5 gave no info\['reward_components'\] at"):
        Trainer(Masked(8), _config(), tmp_path / "b").train()


@settings(max_examples=40, deadline=None)
@given(
    st.dictionaries(st.text(min_size=1, max_size=8), st.text(max_size=12), max_size=6),
    st.permutations(range(3)),
)
def test_file_bytes_do_not_depend_on_the_order_metadata_is_given_in(meta, order) -> None:
    import tempfile
    from pathlib import Path

    tensors = {"w": torch.arange(6.0).reshape(2, 3), "b": torch.ones(2, dtype=torch.float64),
               "i": torch.tensor([1, 2], dtype=torch.int32)}  # fmt: skip
    items = list(meta.items())
    with tempfile.TemporaryDirectory() as d:
        files = []
        names = list(tensors)
        # the first file: tensors in the drawn order, metadata as drawn; the second: both reversed
        orders = ((order, items), (list(reversed(order)), list(reversed(items))))
        for k, (idx, perm) in enumerate(orders):
            shuffled = {names[i]: tensors[names[i]] for i in idx}
            path = Path(d) / f"{k}.safetensors"
            ckpt.write_file(path, shuffled, ckpt.MODEL_FORMAT, dict(perm))
            files.append(path.read_bytes())
        assert files[0] == files[1]
        got, got_meta = ckpt.read_file(Path(d) / "0.safetensors", ckpt.MODEL_FORMAT)
    assert got_meta == meta and all(torch.equal(got[k], tensors[k]) for k in tensors)


def test_rolling_and_cumulative_rates_by_hand() -> None:
    from gatetrace.train.metrics import EpisodeTracker

    # two envs, window 3: episodes end as (step, env, success) = (1, 0, S), (2, 1, F),
    # (3, 0, S), (3, 1, S), (4, 0, F): outcomes S F S S F in env order within a step
    tracker = EpisodeTracker(2, rolling_window=3)
    ends = {1: [(0, True)], 2: [(1, False)], 3: [(0, True), (1, True)], 4: [(0, False)]}
    rates = []
    for step in range(1, 5):
        done, ok = np.zeros(2, dtype=bool), np.zeros(2, dtype=bool)
        for env, success in ends[step]:
            done[env], ok[env] = True, success
        tracker.step(np.ones(2, dtype=np.float32), done, ok)
        rates.append((tracker.cumulative_rate(), tracker.rolling_rate()))
    assert tracker.outcomes.tolist() == [True, False, True, True, False]
    # cumulative 1/1, 1/2, 3/4, 3/5; rolling over the episodes so far until 3 have ended,
    # then the last 3: 1/1, 1/2, (F S S) 2/3, (S S F) 2/3
    assert rates == [(1.0, 1.0), (0.5, 0.5), (0.75, 2 / 3), (0.6, 2 / 3)]
    # the returns and lengths of the period: env 0's episodes 1, 2 and 1 steps long, env 1's 2, 1
    reward, length = tracker.take_period()
    assert (reward, length) == (7 / 5, 7 / 5)
    # convergence, per episode: cumulative 1, 1/2, 2/3, 3/4, 3/5, above 0.5 from episode 3 on
    # (at 2 it is 0.5, not above); above 0.75 it is not at the end. The first whole window of 3
    # (S F S, episode 3) is at 2/3; none of them at 1
    assert cumulative_convergence_episode(tracker.outcomes, 0.5) == 3
    assert cumulative_convergence_episode(tracker.outcomes, 0.75) is None
    assert rolling_convergence_episode(tracker.outcomes, 3, 2 / 3) == 3
    assert rolling_convergence_episode(tracker.outcomes, 3, 1.0) is None
    assert rolling_convergence_episode(tracker.outcomes[:2], 3, 0.5) is None  # no whole window


def test_component_returns_by_hand() -> None:
    # two envs, two components; episodes end as (step, env): (1, 0), (2, 1) | (3, 0) | - |
    # after a reset of the running sums, (4, 1)
    tracker = EpisodeTracker(2, rolling_window=3, components=2)
    steps = [
        ([[1, 0], [0, 2]], [True, False]),
        ([[3, 1], [1, 1]], [False, True]),
        ([[0, 1], [5, 5]], [True, False]),
    ]
    periods = []
    for k, (comps, done) in enumerate(steps):
        c, d = np.asarray(comps, dtype=np.float64), np.asarray(done)
        tracker.step(c.sum(axis=1), d, np.zeros(2, dtype=bool), components=c)
        if k != 0:  # periods: steps 1-2, step 3
            periods.append((tracker.take_period()[0], tracker.take_period_components().tolist()))
    # env 0's first episode (1, 0), env 1's (0+1, 2+1) = (1, 3): means (1, 1.5), return 2.5;
    # then env 0's second, steps 2 and 3: (3+0, 1+1) = (3, 2), return 5
    assert periods == [(2.5, [1.0, 1.5]), (5.0, [3.0, 2.0])]
    assert np.isnan(tracker.take_period_components()).all()  # none ended since
    tracker.reset_running()  # (env 1's (5, 5) in flight is forgotten)
    tracker.step(np.full(2, 2.0), np.array([False, True]), np.zeros(2, dtype=bool),
                 components=np.ones((2, 2)))  # fmt: skip
    assert tracker.take_period_components().tolist() == [1.0, 1.0]
    assert EpisodeTracker(2, 3).take_period_components().shape == (0,)  # no components


def test_a_run_without_finished_episodes_writes_strict_json(tmp_path) -> None:
    # (its success rates were NaN, which json writes as a bare NaN that strict JSON readers,
    # jq and JavaScript among them, refuse)
    class Endless(ReachVectorEnv):  # no episode ends within the run
        def __init__(self, n: int) -> None:
            super().__init__(n, max_steps=10**6, speed=0.0, max_drift=1e-3, radius=0.0)

    summary = Trainer(Endless(8), _config(total_steps=64), tmp_path / "run").train()
    assert summary["episodes"] == 0

    def refuse(name: str) -> None:
        raise ValueError(f"{name} in summary.json")

    stored = json.loads((tmp_path / "run" / "summary.json").read_text(), parse_constant=refuse)
    assert stored["success_cumulative_rate"] is None and stored["success_rolling_rate"] is None


def test_linear_schedules_read_the_step_count_with_the_update_buffer(tmp_path) -> None:
    # ML-Agents counts a buffer's steps before it updates on them (its trainer adds each
    # trajectory's steps, then its optimizer reads the policy's step count): update k of a run of
    # U updates of B steps decays at step k·B, so the first is already one buffer in and the last
    # is at the end (before, they were read one buffer behind: the last update at (U − 1)·B)
    ppo = SMALL_PPO.replace(learning_rate=4e-4, epsilon=0.3, beta=0.01)
    config = RunConfig(SMALL_POLICY, ppo, _config(total_steps=256).train, preset="test")
    Trainer(ReachVectorEnv(8), config, tmp_path / "run").train()
    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    got = [
        tuple(float(r[k]) for k in ("Policy/Learning Rate", "Policy/Epsilon", "Policy/Beta"))
        for r in rows
    ]
    # by hand: (initial − minimum)·(1 − k·64/256) + minimum, k = 1 … 4
    want = [
        (3.00000025e-4, 0.25, 0.0075025),
        (2.0000005e-4, 0.2, 0.005005),
        (1.00000075e-4, 0.15, 0.0025075),
        (1e-10, 0.1, 1e-5),
    ]
    assert [int(r["step"]) for r in rows] == [64, 128, 192, 256]
    assert got == [pytest.approx(w, rel=1e-6) for w in want]


@settings(max_examples=25, deadline=None)
@given(
    layers=st.tuples(st.integers(1, 3), st.integers(1, 3), st.integers(1, 2)),
    widths=st.lists(st.integers(1, 12), min_size=5, max_size=5),
    trunk_depth=st.integers(0, 2),
    head=st.lists(st.integers(1, 6), max_size=2),
    variant=st.sampled_from(["unconstrained", "constrained", "ungated"]),
)
def test_parameter_count_is_the_built_networks_stored_state(
    layers, widths, trunk_depth, head, variant
) -> None:
    # (what the load paths compare a file's tensors with before they build the network)
    from gatetrace.policy import GroupGatedPolicy

    large, small, gate, fusion, trunk = widths
    config = SMALL_POLICY.replace(
        variant=variant, embed_large=large, embed_small=small, gate_hidden=gate,
        fusion_width=fusion, raw_width=fusion + 1, trunk_width=trunk, trunk_depth=trunk_depth,
        lstm_hidden=small + 1, encoder_layers=layers[0], fusion_layers=layers[1],
        lstm_layers=layers[2], head_hidden=tuple(head),
    )  # fmt: skip
    net = GroupGatedPolicy(config)
    assert ckpt.parameter_count(config) == sum(v.numel() for v in net.state_dict().values())


@pytest.mark.parametrize("kind", ["model", "checkpoint"])
def test_a_file_whose_config_describes_a_huge_network_is_refused_before_building_it(
    tmp_path, monkeypatch, kind
) -> None:
    # (a forged config of 65536-wide layers, 1.1 trillion weights, was built first: an
    # out-of-memory kill, or torch's allocator traceback, before the shapes were compared)
    run = tmp_path / "run"
    _trainer(tmp_path, "run", _config(total_steps=64, checkpoint_every=64)).train()
    src = run / "model.safetensors" if kind == "model" else ckpt.latest_checkpoint(run)
    huge = {"fusion_width": 65536, "trunk_width": 65536, "trunk_depth": 256}

    def forge(meta):
        (meta["policy"] if kind == "model" else meta["config"]["policy"]).update(huge)

    _rewrite(src, tmp_path / "forged.safetensors", forge)

    def never(*_a, **_k):
        raise AssertionError("the network was built")

    monkeypatch.setattr(ckpt, "GroupGatedPolicy", never)
    with pytest.raises(GatetraceError) as info:
        ckpt.load_policy(tmp_path / "forged.safetensors")
    stored = ckpt.parameter_count(SMALL_POLICY)
    want = ckpt.parameter_count(SMALL_POLICY.replace(**huge))
    assert str(info.value) == (
        f"{tmp_path / 'forged.safetensors'} does not match its stored policy config: the config "
        f"describes a network of {want:,} weights, the file's tensors hold {stored:,}"
    )


def test_a_network_too_large_to_load_here_is_refused_before_building_it() -> None:
    n = ckpt.parameter_count(SMALL_POLICY)
    ckpt.check_buildable(SMALL_POLICY, n, "m.safetensors", have=SMALL_POLICY.num_weights * 4)
    with pytest.raises(GatetraceError, match=r"^m.safetensors: its policy's [\d,]+ weights need"):
        ckpt.check_buildable(SMALL_POLICY, n, "m.safetensors", have=SMALL_POLICY.num_weights)
    # a network not much larger than the file's tensors is built, their misfits named after
    ckpt.check_buildable(SMALL_POLICY, n // 2, "m.safetensors", have=None)
    big = SMALL_POLICY.replace(fusion_width=4096)
    with pytest.raises(GatetraceError, match="does not match its stored policy config"):
        ckpt.check_buildable(big, 2**19, "m.safetensors", have=None)
    ckpt.check_buildable(big, ckpt.parameter_count(big) // 2, "m.safetensors", have=None)


def test_a_file_of_a_newer_format_or_version_says_so(tmp_path) -> None:
    from safetensors import safe_open
    from safetensors.torch import save_file

    _trainer(tmp_path, "run", _config(total_steps=64, checkpoint_every=10**6)).train()
    with safe_open(str(tmp_path / "run" / "model.safetensors"), framework="pt") as f:
        header = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    for version, newer in (("3", True), ("0", False), ("x", False)):
        save_file(tensors, str(tmp_path / "v.safetensors"), metadata={**header,
                  "format_version": version})  # fmt: skip
        with pytest.raises(GatetraceError, match=f"format version {version}, this") as info:
            ckpt.load_policy(tmp_path / "v.safetensors")
        assert ("written by a newer gatetrace" in str(info.value)) is newer
    assert ckpt.is_newer_version("99.0") and ckpt.is_newer_version("0.1.1")
    for v in ("0.1.0", "0.0.9", None, 2, "dev"):
        assert not ckpt.is_newer_version(v)


def test_the_latest_checkpoint_is_the_highest_update_and_only_a_checkpoints_name(tmp_path) -> None:
    # (sorted by name, a ckpt_backup.safetensors kept by hand was the newest, and resumed from)
    folder = tmp_path / "checkpoints"
    folder.mkdir()
    assert ckpt.latest_checkpoint(tmp_path) is None
    for name in ("ckpt_backup.safetensors", "ckpt_0000100 copy.safetensors",
                 "ckpt_0000009.safetensors", "ckpt_10000000.safetensors",
                 "ckpt_0000020.safetensors"):  # fmt: skip
        (folder / name).write_bytes(b"")
    assert [p.name for p in ckpt.checkpoint_files(tmp_path)] == [
        "ckpt_0000009.safetensors", "ckpt_0000020.safetensors", "ckpt_10000000.safetensors"
    ]  # fmt: skip
    assert ckpt.latest_checkpoint(tmp_path) == folder / "ckpt_10000000.safetensors"


def test_pruning_keeps_the_newest_checkpoints_by_update_and_no_other_file(tmp_path) -> None:
    # (pruned by name, a ckpt_backup.safetensors kept by hand took a place among the newest,
    # and a hand copy such as "ckpt_0000001 copy.safetensors" was deleted with the old ones)
    import dataclasses

    config = _config()
    config = dataclasses.replace(config, train=config.train.replace(keep_checkpoints=2))
    trainer = _trainer(tmp_path, "run", config)
    folder = trainer.run_dir / "checkpoints"
    folder.mkdir(parents=True, exist_ok=True)
    own = ("ckpt_backup.safetensors", "ckpt_0000001 copy.safetensors")
    for name in own:
        (folder / name).write_bytes(b"kept by hand")
    for update in (1, 2, 3):
        trainer.update_count = update
        trainer.save_checkpoint()
    assert sorted(p.name for p in folder.iterdir()) == sorted(
        [*own, "ckpt_0000002.safetensors", "ckpt_0000003.safetensors"]
    )
    assert all((folder / name).read_bytes() == b"kept by hand" for name in own)


def test_an_env_that_reports_no_success_is_warned_of(tmp_path) -> None:
    # (training's success rates stayed 0 without a word)
    class NoSuccess(ReachVectorEnv):
        def step(self, actions):
            obs, reward, terminated, truncated, infos = super().step(actions)
            return obs, reward, terminated, truncated, {"final_obs": infos["final_obs"]}

    with pytest.warns(UserWarning, match="so the trainer counts no episode as a success"):
        Trainer(NoSuccess(8), _config(total_steps=1024), tmp_path / "run").train()
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # (success read another way: nothing to warn of)
        Trainer(NoSuccess(8), _config(total_steps=1024), tmp_path / "fn",
                success_fn=lambda i, te, tr: te).train()  # fmt: skip
