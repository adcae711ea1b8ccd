"""Demonstrations and behavioural cloning: recording, the file, sequence cutting, the loss."""

from __future__ import annotations

import csv
import itertools
import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gatetrace.cli import main
from gatetrace.errors import GatetraceError
from gatetrace.policy import distributions as dist
from gatetrace.train.config import RunConfig
from gatetrace.train.demos import (
    Demos,
    demo_sequences,
    discounted_returns,
    load_demos,
    record_scripted,
    save_demos,
)
from gatetrace.train.toy import ReachVectorEnv
from gatetrace.train.trainer import Trainer
from test_train import _config, _params

torch.set_num_threads(1)


def _toy_demos(steps: int = 400, episode: int = 25, seed: int = 0) -> Demos:
    """A stream whose action is a fixed function of the observation (learnable exactly)."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(steps, 10)).astype(np.float32)
    actions = (np.sign(obs[:, :3]) + 1).astype(np.int64)  # axis k follows the sign of obs[k]
    starts = np.arange(steps) % episode == 0
    rewards = rng.normal(size=steps).astype(np.float32)
    return Demos(obs, actions, starts, {"source": "test"}, rewards)


def test_scripted_demos_record_the_pilots_successful_episodes() -> None:
    demos = record_scripted("small", episodes=4, seed=0)
    m = demos.meta
    assert m["episodes_kept"] + m["episodes_failed"] == 4 and m["episodes_kept"] >= 1
    assert demos.episodes == m["episodes_kept"] and demos.obs.shape == (demos.steps, 16)
    assert demos.actions.min() >= 0 and demos.actions.max() <= 2
    # every kept episode ends within the target radius (the last rows' goal vector is short)
    ends = np.r_[np.flatnonzero(demos.starts)[1:], demos.steps] - 1
    goal_m = demos.obs[ends, 0:2] * 256.0  # the small city is 256 m wide
    assert np.all(np.linalg.norm(goal_m, axis=1) < 10.0 + 1e-3)
    # deterministic: the same seed flies the same steps
    again = record_scripted("small", episodes=4, seed=0)
    assert np.array_equal(again.obs, demos.obs) and np.array_equal(again.actions, demos.actions)


def _route_cost(pilot, path: np.ndarray, omega: tuple[float, float]) -> tuple[int, float]:
    """(steps, out-of-coverage steps) of a planned path on the pilot's planning grid, worked
    out from the cell centres it passes (the first point is the start, the last the target,
    both in their cells)."""
    r = pilot.plan_res_m
    cells = np.vstack([(np.floor(path[0, :2] / r) + 0.5) * r, path[1:-1, :2]])
    city = pilot.grid.city
    d = np.min(np.hypot(*(cells[:, None, :] - np.asarray(city.towers)[None]).transpose(2, 0, 1)),
               axis=1)  # fmt: skip
    out = (d >= city.coverage_radius_m).astype(float)
    return len(cells) - 1, float(np.sum(0.5 * (out[1:] + out[:-1])))


@settings(max_examples=12, deadline=None)
@given(st.floats(0.0, 1.0))
def test_a_preference_aware_plan_is_the_cheapest_for_its_preference(w0: float) -> None:
    """The route planned for ω costs no more under ω (steps·ω0 + out-of-coverage steps·ω1, as
    the reward's two weighted terms pay) than the shortest route or the routes planned for the
    extreme preferences; weighing coverage never adds out-of-coverage steps."""
    from gatetrace.env import UrbanDroneEnv
    from gatetrace.env.pilot import ScriptedPilot

    env = UrbanDroneEnv("small")
    _, info = env.reset(seed=0)
    pilot = ScriptedPilot(env.batch.grid, env.config.v_max_mps, env.config.dt_s, margin_m=8.0)
    start, target = info["position"], info["target"]
    omega = (w0, 1.0 - w0)
    routes = {
        k: pilot.plan(start, target, pref).copy()
        for k, pref in (("mine", omega), ("shortest", None), ("time", (1.0, 0.0)),
                        ("coverage", (0.0, 1.0)))
    }  # fmt: skip
    cost = {k: _route_cost(pilot, p, omega) for k, p in routes.items()}
    weighted = {k: n * omega[0] + out * omega[1] for k, (n, out) in cost.items()}
    tie = 1e-3 * 2.0 * 256.0  # (the length tie-break: at most 1e-3 per metre of a route)
    assert all(weighted["mine"] <= w + tie for w in weighted.values()), (weighted, cost)
    assert cost["coverage"][1] <= cost["time"][1] and cost["time"][0] <= cost["coverage"][0]
    assert cost["coverage"][1] < cost["shortest"][1]  # (the small city's route can do better)


def test_a_preference_that_is_not_two_weights_is_refused() -> None:
    from gatetrace.env import UrbanDroneEnv
    from gatetrace.env.pilot import ScriptedPilot

    env = UrbanDroneEnv("small")
    _, info = env.reset(seed=0)
    pilot = ScriptedPilot(env.batch.grid, env.config.v_max_mps, env.config.dt_s)
    for bad in ((0.5,), (0.5, 0.5, 0.0), (1.5, -0.5), (float("nan"), 0.5), "ab", {"w": 1}):
        with pytest.raises(GatetraceError, match=r"preference must be two weights \(ω0, ω1\)"):
            pilot.plan(info["position"], info["target"], bad)
    with pytest.raises(GatetraceError, match="preference_aware must be true or false"):
        record_scripted("small", episodes=1, preference_aware="yes")


def test_preference_aware_demonstrations_trade_time_for_coverage() -> None:
    """The same episodes (seeds, so preferences) flown both ways: planned for their preference,
    the episodes that weigh coverage most fly longer and out of coverage less, and the meta
    says how they were flown."""
    plain = record_scripted("small", episodes=8, seed=0)
    aware = record_scripted("small", episodes=8, seed=0, preference_aware=True)
    assert plain.meta["preference_aware"] is False and aware.meta["preference_aware"] is True
    assert plain.episodes == aware.episodes == 8

    def per_episode(d: Demos) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ep = np.cumsum(d.starts) - 1
        out = np.bincount(ep, weights=d.obs[:, 12] < 0.5)
        return np.bincount(ep), out, d.obs[d.starts, 14]

    (n0, out0, w1), (n1, out1, w1b) = per_episode(plain), per_episode(aware)
    assert np.array_equal(w1, w1b)  # the same preferences, episode by episode
    heavy = w1 > 0.5
    assert heavy.sum() >= 3
    assert out1[heavy].sum() < out0[heavy].sum() and n1[heavy].sum() > n0[heavy].sum()


def test_demo_file_round_trip_and_bad_files(tmp_path) -> None:
    demos = _toy_demos()
    path = save_demos(tmp_path / "d.npz", demos)
    back = load_demos(path)
    assert np.array_equal(back.obs, demos.obs) and np.array_equal(back.actions, demos.actions)
    assert np.array_equal(back.starts, demos.starts) and back.meta == demos.meta
    assert np.array_equal(back.rewards, demos.rewards)
    plain = Demos(demos.obs, demos.actions, demos.starts)  # rewards are optional
    assert load_demos(save_demos(tmp_path / "p.npz", plain)).rewards is None
    with pytest.raises(GatetraceError, match="rewards must be 400 finite numbers"):
        Demos(demos.obs, demos.actions, demos.starts, rewards=np.full(400, np.nan, np.float32))
    with pytest.raises(GatetraceError, match="does not exist"):
        load_demos(tmp_path / "missing.npz")
    with pytest.raises(GatetraceError, match="is a folder, not a demonstration file"):
        load_demos(tmp_path)  # (it was said not to exist)
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(GatetraceError, match=r"demonstration file: not an \.npz") as e:
        load_demos(tmp_path / "junk.npz")
    assert "pickle" not in str(e.value)  # numpy's advice to load it unsafely is not passed on
    np.savez(tmp_path / "other.npz", obs=demos.obs)
    with pytest.raises(GatetraceError, match="lacks actions, starts, meta"):
        load_demos(tmp_path / "other.npz")
    with pytest.raises(GatetraceError, match=r"must end in \.npz"):
        save_demos(tmp_path / "d.txt", demos)
    bad = demos.obs.copy()
    bad[7, 3] = np.nan
    with pytest.raises(GatetraceError, match="observation 7 is not finite"):
        Demos(bad, demos.actions, demos.starts)
    with pytest.raises(GatetraceError, match="exceed the policy's 2 choices"):
        demos.check_for(10, (3, 2, 3))
    with pytest.raises(GatetraceError, match="16 and 3"):
        demos.check_for(16, (3, 3, 3))


@settings(max_examples=60, deadline=None)
@given(steps=st.integers(1, 200), length=st.integers(1, 40), episode=st.integers(1, 50))
def test_demo_sequences_keep_the_stream_in_order(steps: int, length: int, episode: int) -> None:
    demos = _toy_demos(steps, episode)
    if steps < length:
        with pytest.raises(GatetraceError, match="fewer than one sequence"):
            demo_sequences(demos, length)
        return
    obs, act, starts = demo_sequences(demos, length)
    s = steps // length
    assert obs.shape == (length, s, 10) and act.shape == (length, s, 3)
    assert starts.shape == (length, s)
    # sequence j, step t is stream step j·length + t
    flat = obs.transpose(1, 0, 2).reshape(-1, 10)
    assert np.array_equal(flat, demos.obs[: s * length])
    assert np.array_equal(act.transpose(1, 0, 2).reshape(-1, 3), demos.actions[: s * length])
    # episode starts are kept, and every sequence starts afresh
    expect = demos.starts[: s * length].reshape(s, length).T.astype(np.float32)
    expect[0] = 1.0
    assert np.array_equal(starts, expect)


@settings(max_examples=60, deadline=None)
@given(
    steps=st.integers(1, 120),
    episode=st.integers(1, 30),
    gamma=st.floats(0.0, 1.0),
)
def test_discounted_returns_follow_the_recursion_within_episodes(
    steps: int, episode: int, gamma: float
) -> None:
    demos = _toy_demos(steps, episode)
    g = discounted_returns(demos, gamma).astype(np.float64)
    r = demos.rewards.astype(np.float64)
    last = np.r_[demos.starts[1:], True]  # the step before a start ends its episode
    np.testing.assert_allclose(g[last], r[last], rtol=1e-5, atol=1e-5)
    inner = np.flatnonzero(~last)
    np.testing.assert_allclose(g[inner], r[inner] + gamma * g[inner + 1], rtol=1e-4, atol=1e-4)
    with pytest.raises(GatetraceError, match="no rewards"):
        discounted_returns(Demos(demos.obs, demos.actions, demos.starts), gamma)


def _cut_every_other(demos: Demos) -> Demos:
    """``demos`` with every other episode (the 2nd, 4th, …) cut by a time limit."""
    first = np.flatnonzero(demos.starts)
    ends = np.r_[first[1:], demos.steps] - 1
    truncated = np.zeros(demos.steps, dtype=bool)
    truncated[ends[1::2]] = True
    return Demos(demos.obs, demos.actions, demos.starts, demos.meta, demos.rewards, truncated)


def test_time_limited_episodes_are_marked_and_checked() -> None:
    obs, act = np.zeros((8, 10), np.float32), np.ones((8, 3), np.int64)
    starts = np.array([1, 0, 0, 1, 0, 1, 0, 0], dtype=bool)  # episodes 0–2, 3–4, 5–7
    rewards = np.array([1, 1, 1, 2, 2, 3, 3, 3], dtype=np.float32)
    cut = np.zeros(8, dtype=bool)
    cut[4] = True  # the second episode ends by a time limit
    demos = Demos(obs, act, starts, rewards=rewards, truncated=cut)
    assert demos.returns_known.tolist() == [1, 1, 1, 0, 0, 1, 1, 1]
    assert Demos(obs, act, starts, rewards=rewards).returns_known.all()  # no flags: terminal
    # the returns are the same sums either way (γ = 0.5): the cut episode's are partial
    g = [1 + 0.5 + 0.25, 1 + 0.5, 1, 2 + 1, 2, 3 + 1.5 + 0.75, 3 + 1.5, 3]
    np.testing.assert_allclose(discounted_returns(demos, 0.5), g)
    inner = cut.copy()
    inner[1] = True  # (episode 0 goes on after step 1)
    with pytest.raises(GatetraceError, match="step 1 is marked truncated but is not its episode"):
        Demos(obs, act, starts, rewards=rewards, truncated=inner)
    with pytest.raises(GatetraceError, match=r"truncation flags must be 8 booleans, got int64"):
        Demos(obs, act, starts, rewards=rewards, truncated=cut.astype(np.int64))
    with pytest.raises(GatetraceError, match=r"8 booleans, got bool of shape \(7,\)"):
        Demos(obs, act, starts, rewards=rewards, truncated=cut[:7])


def test_the_value_targets_leave_the_time_limited_episodes_out(tmp_path) -> None:
    demos = _cut_every_other(_toy_demos(steps=400, episode=25))

    def value_loss(rewards: np.ndarray, name: str) -> float:
        d = Demos(demos.obs, demos.actions, demos.starts, {}, rewards, demos.truncated)
        trainer = Trainer(ReachVectorEnv(8), _bc_config(), tmp_path / name, demos=d)
        with torch.no_grad():
            return float(trainer._bc_loss(16, with_value=True)[1])

    base = value_loss(demos.rewards, "base")
    # (they were fitted as if the time limit were a terminal state: the loss followed them)
    cut_only = np.where(demos.returns_known, demos.rewards, demos.rewards + 1000.0)
    assert value_loss(cut_only.astype(np.float32), "cut") == base
    whole_only = np.where(demos.returns_known, demos.rewards + 1000.0, demos.rewards)
    assert value_loss(whole_only.astype(np.float32), "whole") > base + 1e4
    ends = np.r_[demos.starts[1:], True]  # every episode cut by a time limit
    d = Demos(demos.obs, demos.actions, demos.starts, {}, demos.rewards, ends)
    trainer = Trainer(ReachVectorEnv(8), _bc_config(), tmp_path / "all", demos=d)
    assert float(trainer._bc_loss(16, with_value=True)[1]) == 0.0  # no return to fit


def test_truncation_flags_round_trip_and_version_one_files_still_read(tmp_path) -> None:
    import json

    demos = _cut_every_other(_toy_demos())
    back = load_demos(save_demos(tmp_path / "cut.npz", demos))
    assert np.array_equal(back.truncated, demos.truncated)
    assert np.array_equal(back.returns_known, demos.returns_known)
    with np.load(tmp_path / "cut.npz") as data:
        assert json.loads(str(data["meta"]))["format"] == "gatetrace-demos-v2"
    # a stream without flags is written as before (v1), which older versions read too
    plain = _toy_demos()
    with np.load(save_demos(tmp_path / "plain.npz", plain)) as data:
        assert json.loads(str(data["meta"]))["format"] == "gatetrace-demos-v1"
        assert "truncated" not in data.files
        arrays = {k: data[k] for k in data.files}
    assert load_demos(tmp_path / "plain.npz").truncated is None
    arrays["meta"] = np.array(json.dumps({"format": "gatetrace-demos-v3"}))
    np.savez(tmp_path / "newer.npz", **arrays)
    with pytest.raises(GatetraceError, match=r"format gatetrace-demos-v3, which a newer gatetrace"):
        load_demos(tmp_path / "newer.npz")
    arrays["meta"] = np.array(json.dumps({"format": "gatetrace-demos-v2"}))
    np.savez(tmp_path / "bad.npz", **arrays, truncated=plain.starts.astype(np.uint8))
    with pytest.raises(GatetraceError, match="truncation flags must be 400 booleans, got uint8"):
        load_demos(tmp_path / "bad.npz")


def _bc_config(
    strength: float = 2.0, bc_steps: int = 0, total: int = 64 * 12, checkpoint_every: int = 64 * 6
) -> RunConfig:
    c = _config(total_steps=total, checkpoint_every=checkpoint_every)
    train = c.train.replace(demos="test", bc_strength=strength, bc_steps=bc_steps)
    return RunConfig(c.policy, c.ppo, train, preset="test")


def _demo_accuracy(trainer: Trainer, demos: Demos) -> float:
    obs, act, starts = (torch.from_numpy(x) for x in demo_sequences(demos, 4))
    with torch.no_grad():
        out = trainer.policy(obs, trainer.policy.initial_state(obs.shape[1]), starts)
    return float((dist.mode(out.logits) == act).float().mean())


def test_cloning_teaches_the_demonstrated_actions(tmp_path) -> None:
    demos = _toy_demos(steps=800)
    config = _bc_config(total=64 * 40)
    ppo = config.ppo.replace(learning_rate=3e-3, learning_rate_schedule="constant")
    config = RunConfig(config.policy, ppo, config.train, preset="test")
    trainer = Trainer(ReachVectorEnv(8), config, tmp_path / "bc", demos=demos)
    before = _demo_accuracy(trainer, demos)
    trainer.train()
    after = _demo_accuracy(trainer, demos)
    rows = list(csv.DictReader(open(tmp_path / "bc" / "metrics.csv")))
    losses = [float(r["Losses/Pretraining Loss"]) for r in rows]
    assert losses[-1] < 0.5 * losses[0]
    assert before < 0.4 and after > 0.65  # measured 0.31 → 0.75
    # without cloning the same training does not learn the demonstrated rule
    c = _config(total_steps=64 * 40)
    plain = Trainer(ReachVectorEnv(8), RunConfig(c.policy, ppo, c.train), tmp_path / "plain")
    plain.train()
    assert _demo_accuracy(plain, demos) < 0.4  # measured 0.16
    assert "Losses/Pretraining Loss" not in open(tmp_path / "plain" / "metrics.csv").readline()


def test_cloning_weight_decays_and_demos_must_match_the_config(tmp_path) -> None:
    demos = _toy_demos()
    config = _bc_config(bc_steps=64 * 4, total=64 * 5)  # (the weight is 0 from the 4th update)
    trainer = Trainer(ReachVectorEnv(8), config, tmp_path / "d", demos=demos)
    trainer.train()
    rows = list(csv.DictReader(open(tmp_path / "d" / "metrics.csv")))
    strength = [float(r["Policy/BC Strength"]) for r in rows]
    # decayed at the step count with the buffer trained on, as the learning rate is: the
    # update on the k-th buffer of 64 steps at 64·k (it lagged one buffer: 2.0, 1.5, 1.0, 0.5,
    # and a weight still > 0 on the buffer that ends at bc_steps)
    assert strength == pytest.approx([1.5, 1.0, 0.5, 0.0, 0.0])
    assert np.isnan(float(rows[-1]["Losses/Pretraining Loss"]))
    with pytest.raises(GatetraceError, match="no demonstrations were given"):
        Trainer(ReachVectorEnv(8), _bc_config(), tmp_path / "e")
    with pytest.raises(GatetraceError, match="train demos is not set"):
        Trainer(ReachVectorEnv(8), _config(), tmp_path / "f", demos=demos)


def test_pretraining_then_resume_continues_exactly(tmp_path) -> None:
    demos = _toy_demos()
    c = _bc_config(total=64 * 4, checkpoint_every=64 * 2)  # (4 updates: the checks need no more)
    ppo = c.ppo.replace(learning_rate=3e-3)
    config = RunConfig(c.policy, ppo, c.train.replace(bc_pretrain_steps=500), preset="test")
    full = Trainer(ReachVectorEnv(8), config, tmp_path / "full", demos=demos)
    summary = full.train()
    first, last = summary["bc_pretrain_loss_first_last"]
    assert last < 0.8 * first  # the cloning-only steps fit the demonstrations
    names = sorted(p.name for p in (tmp_path / "full" / "checkpoints").glob("ckpt_*"))
    assert names[0] == "ckpt_0000000.safetensors"  # written right after pretraining
    # resuming from that checkpoint does not pretrain again, and from a later one neither
    for name in ("ckpt_0000000.safetensors", "ckpt_0000002.safetensors"):
        resumed = Trainer(ReachVectorEnv(8), config, tmp_path / name[:9], demos=demos)
        resumed.load_checkpoint(tmp_path / "full" / "checkpoints" / name)
        again = resumed.train()
        pf, pr = _params(full), _params(resumed)
        assert all(torch.equal(pf[k], pr[k]) for k in pf), name
        assert again["bc_pretrain_loss_first_last"] == [first, last]
    with pytest.raises(GatetraceError, match="needs demonstrations"):
        Trainer(ReachVectorEnv(8), _config(), tmp_path / "g").pretrain()


def test_resume_from_the_pretraining_checkpoint_drops_the_lost_tensorboard_rows(tmp_path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    class Interrupt(Exception):
        pass

    class CrashingEnv(ReachVectorEnv):
        calls = 0

        def step(self, actions):
            CrashingEnv.calls += 1
            if CrashingEnv.calls == 8 * 2 + 3:  # in the 3rd update: two rows, no checkpoint yet
                raise Interrupt
            return super().step(actions)

    demos = _toy_demos()
    c = _bc_config(total=64 * 4)
    config = RunConfig(c.policy, c.ppo, c.train.replace(bc_pretrain_steps=20), preset="test")
    run = tmp_path / "run"
    with pytest.raises(Interrupt):
        Trainer(CrashingEnv(8), config, run, demos=demos).train()
    assert [p.name for p in (run / "checkpoints").iterdir()] == ["ckpt_0000000.safetensors"]
    resumed = Trainer(ReachVectorEnv(8), config, run, demos=demos)
    resumed.load_checkpoint(run / "checkpoints" / "ckpt_0000000.safetensors")
    resumed.train()
    acc = EventAccumulator(str(run / "tb"))
    acc.Reload()
    steps = [e.step for e in acc.Scalars("Losses/Value Loss")]
    assert steps == [64, 128, 192, 256]  # the lost piece's rows at 64 and 128 are not shown
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    assert [int(r["step"]) for r in rows] == steps


def _noisy_demos() -> Demos:
    """The toy stream with a fifth of its actions replaced at random: labels no policy fits."""
    demos = _toy_demos()
    rng = np.random.default_rng(1)
    flip = rng.random(demos.steps) < 0.2
    actions = demos.actions.copy()
    actions[flip] = rng.integers(0, 3, size=(int(flip.sum()), 3))
    return Demos(demos.obs, actions, demos.starts, demos.meta, demos.rewards)


def _demo_logits(trainer: Trainer) -> torch.Tensor:
    obs, _, starts = trainer._demo
    with torch.no_grad():
        return trainer.policy(obs, trainer.policy.initial_state(obs.shape[1]), starts).logits


def test_sharpening_and_relabelling_after_pretraining(tmp_path) -> None:
    demos = _noisy_demos()
    c = _bc_config()
    ppo = c.ppo.replace(learning_rate=3e-3)
    # (150 steps: the checks below hold after any pretraining; measured 0.77 of the steps' actions
    # relabelled and a 0.56 entropy ratio, 0.58 and 0.40 after 300 steps)
    plain = RunConfig(c.policy, ppo, c.train.replace(bc_pretrain_steps=150), preset="test")
    sharp = RunConfig(
        c.policy, ppo, plain.train.replace(bc_sharpen=3.0, bc_relabel=True), preset="test"
    )
    a = Trainer(ReachVectorEnv(8), plain, tmp_path / "a", demos=demos)
    b = Trainer(ReachVectorEnv(8), sharp, tmp_path / "b", demos=demos)
    a.pretrain()
    b.pretrain()
    la, lb = _demo_logits(a), _demo_logits(b)
    # the same pretraining, then every logit times 3: the same most likely actions, sharper
    torch.testing.assert_close(lb, 3.0 * la, rtol=1e-5, atol=1e-5)
    assert torch.equal(dist.mode(la), dist.mode(lb))
    assert float(dist.entropy(lb).mean()) < 0.8 * float(dist.entropy(la).mean())
    # relabelled: the cloning term now asks for the pretrained policy's own most likely actions
    pilot = a._demo[1]
    assert torch.equal(b._demo[1], dist.mode(lb))
    changed = float((b._demo[1] != pilot).any(dim=-1).float().mean())
    assert b._relabelled == pytest.approx(changed) and 0.05 < changed < 0.9
    assert torch.equal(a._demo[1], pilot) and a._relabelled is None


def test_relabelled_run_resumes_exactly(tmp_path) -> None:
    demos = _noisy_demos()
    c = _bc_config(total=64 * 4, checkpoint_every=64 * 2)  # (4 updates: the checks need no more)
    train = c.train.replace(bc_pretrain_steps=200, bc_sharpen=2.0, bc_relabel=True)
    config = RunConfig(c.policy, c.ppo.replace(learning_rate=3e-3), train, preset="test")
    full = Trainer(ReachVectorEnv(8), config, tmp_path / "full", demos=demos)
    summary = full.train()
    assert 0.0 < summary["bc_relabelled_fraction"] < 1.0
    for name in ("ckpt_0000000.safetensors", "ckpt_0000002.safetensors"):
        resumed = Trainer(ReachVectorEnv(8), config, tmp_path / name[:9], demos=demos)
        resumed.load_checkpoint(tmp_path / "full" / "checkpoints" / name)
        assert torch.equal(resumed._demo[1], full._demo[1])  # not the pilot's labels again
        again = resumed.train()
        pf, pr = _params(full), _params(resumed)
        assert all(torch.equal(pf[k], pr[k]) for k in pf), name
        assert again["bc_relabelled_fraction"] == summary["bc_relabelled_fraction"]
    short = Demos(demos.obs[:200], demos.actions[:200], demos.starts[:200], demos.meta)
    other = Trainer(ReachVectorEnv(8), config, tmp_path / "other", demos=short)
    with pytest.raises(GatetraceError, match="relabelled demonstrations that do not fit"):
        other.load_checkpoint(tmp_path / "full" / "checkpoints" / "ckpt_0000000.safetensors")


@pytest.mark.parametrize("pretrain_lr", [None, 0.02])
def test_pretraining_learning_rate_decays_on_a_cosine(tmp_path, monkeypatch, pretrain_lr) -> None:
    demos = _toy_demos()
    c = _bc_config()
    train = c.train.replace(
        bc_pretrain_steps=40, bc_pretrain_decay=True, bc_pretrain_lr=pretrain_lr
    )
    config = RunConfig(c.policy, c.ppo, train)
    trainer = Trainer(ReachVectorEnv(8), config, tmp_path / "d", demos=demos)
    rates: list[float] = []
    step = trainer.optimizer.step

    def record(*args, **kwargs):
        rates.append(trainer.optimizer.param_groups[0]["lr"])
        return step(*args, **kwargs)

    monkeypatch.setattr(trainer.optimizer, "step", record)
    trainer.pretrain()
    assert c.ppo.learning_rate != 0.02  # so the two cases tell the rates apart
    lr = c.ppo.learning_rate if pretrain_lr is None else pretrain_lr
    assert len(rates) == 60  # 40 cloning steps, then 20 of the value head at the initial rate
    assert rates[0] == pytest.approx(lr) and rates[20] == pytest.approx(0.5 * lr)
    assert rates[39] == pytest.approx(lr * 0.5 * (1 + np.cos(np.pi * 39 / 40)))
    assert all(a > b for a, b in itertools.pairwise(rates[:40]))
    assert rates[40:] == [lr] * 20
    # the PPO updates that follow run at the PPO rate: its linear decay, which the first update
    # reads one buffer in (64 of the run's 768 steps, as ML-Agents reads it)
    trainer._start_segment()
    trainer.collect()
    trainer.update()
    assert rates[-1] == pytest.approx(c.ppo.learning_rate * (1 - 64 / 768), rel=1e-3)


def test_cloning_settings_need_demonstrations() -> None:
    # (without demos the trainer clones nothing: they were accepted and ignored)
    c = _config().train
    for change in ({"bc_pretrain_steps": 10}, {"bc_steps": 4096}):
        with pytest.raises(GatetraceError, match=r"bc_pretrain_steps and bc_steps need demos"):
            c.replace(**change)
    with pytest.raises(GatetraceError, match=r"bc_pretrain_decay .*need bc_pretrain_steps > 0"):
        c.replace(demos="scripted", bc_pretrain_decay=True)
    assert c.replace(demos="scripted", bc_pretrain_steps=10, bc_steps=4096).bc_steps == 4096


def test_preference_aware_demonstrations_need_the_scripted_pilot() -> None:
    from gatetrace.train.run import build_run_config

    c = _config().train
    with pytest.raises(GatetraceError, match=r"demo_preference_aware .*needs demos 'scripted'"):
        c.replace(demo_preference_aware=True)
    with pytest.raises(GatetraceError, match="demo_preference_aware must be true or false"):
        c.replace(demos="scripted", demo_preference_aware=1)
    assert build_run_config(recipe="preference").train.demo_preference_aware is True
    assert build_run_config(recipe="sharp").train.demo_preference_aware is False
    with pytest.raises(GatetraceError, match="--demo-preference-aware acts on demonstrations"):
        build_run_config(demo_preference_aware=True)


def test_sharpen_and_relabel_settings_are_checked() -> None:
    c = _bc_config().train.replace(bc_pretrain_steps=10)
    with pytest.raises(GatetraceError, match="bc_sharpen must lie in"):
        c.replace(bc_sharpen=0.0)
    with pytest.raises(GatetraceError, match="bc_pretrain_decay must be true or false"):
        c.replace(bc_pretrain_decay=1)
    with pytest.raises(GatetraceError, match="bc_relabel must be true or false"):
        c.replace(bc_relabel="yes")
    with pytest.raises(GatetraceError, match="need bc_pretrain_steps > 0"):
        c.replace(bc_pretrain_steps=0, bc_relabel=True)
    with pytest.raises(GatetraceError, match="bc_pretrain_lr must lie in"):
        c.replace(bc_pretrain_lr=-1e-3)
    with pytest.raises(GatetraceError, match="need bc_pretrain_steps > 0"):
        c.replace(bc_pretrain_steps=0, bc_pretrain_lr=1e-3)


def test_pretraining_options_without_a_pretraining_are_named_as_given() -> None:
    # (the config's check named all four fields, whichever option was given)
    from gatetrace.train.run import build_run_config

    with pytest.raises(GatetraceError, match=r"^--bc-sharpen acts on the cloning pretraining: "):
        build_run_config(demos="scripted", bc_sharpen=2.0)
    with pytest.raises(GatetraceError, match=r"^--bc-pretrain-lr, --bc-relabel act on the "):
        build_run_config(demos="scripted", bc_relabel=True, bc_pretrain_lr=1e-3)
    with pytest.raises(GatetraceError, match=r"^--bc-sharpen acts on the cloning pretraining"):
        build_run_config(recipe="sharp", bc_pretrain_steps=0, bc_sharpen=2.0)
    # an option set to do nothing is no refusal; a recipe's pretraining is one to act on
    assert build_run_config(demos="scripted", bc_relabel=False, bc_sharpen=1.0).train.demos
    assert build_run_config(recipe="cloning", bc_sharpen=2.0).train.bc_sharpen == 2.0


def test_record_demos_refuses_its_output_path_before_flying(tmp_path, capsys, monkeypatch) -> None:
    def fly(*args, **kwargs):
        raise AssertionError("the episodes were flown before the output path was checked")

    monkeypatch.setattr("gatetrace.train.demos.record_scripted", fly)
    (tmp_path / "a_file").write_text("x")
    (tmp_path / "folder.npz").mkdir()
    for out, needle in (
        (tmp_path / "demos.txt", "must end in .npz"),
        (tmp_path / "folder.npz", "it is a folder, not a file"),
        (tmp_path / "a_file" / "demos.npz", "is a file, not a folder"),
    ):
        code = main(["record-demos", "--out", str(out), "--env-preset", "small", "--no-progress"])
        assert code == 2 and needle in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "folder.npz"]


def test_record_demos_draws_its_bar_on_stderr(tmp_path, capsys, monkeypatch) -> None:
    # (on rich's default console, stdout, before the line a script reads)
    out = tmp_path / "demos.npz"
    monkeypatch.setenv("TTY_COMPATIBLE", "1")  # (stderr taken for a terminal)
    args = ["record-demos", "--out", str(out), "--env-preset", "small", "--episodes", "1"]
    assert main(args) == 0
    printed = capsys.readouterr()
    assert "scripted demonstrations" in printed.err
    assert printed.out.startswith(f"wrote {out}: ") and printed.out.count("\n") == 1


def test_record_demos_command_and_train_with_the_file(tmp_path, capsys) -> None:
    out = tmp_path / "demos.npz"
    assert main(["record-demos", "--out", str(out), "--env-preset", "small", "--episodes", "3",
                 "--no-progress"]) == 0  # fmt: skip
    assert "successful episodes" in capsys.readouterr().out
    run = tmp_path / "run"
    code = main([
        "train", "--out", str(run), "--env-preset", "small", "--demos", str(out),
        "--total-steps", "4096", "--no-progress", "--bc-strength", "1.0",
    ])  # fmt: skip
    assert code == 0
    assert load_demos(run / "demos.npz").steps == load_demos(out).steps  # the run's own copy
    header = open(run / "metrics.csv").readline()
    assert "Losses/Pretraining Loss" in header
    # a missing demonstration file is one error, and no run folder is left behind
    code = main(["train", "--out", str(tmp_path / "bad"), "--env-preset", "small",
                 "--demos", str(tmp_path / "nope.npz"), "--no-progress"])  # fmt: skip
    assert code != 0 and "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    # demonstrations of another env (here: flown at another time step) are refused, naming it
    code = main(["train", "--out", str(tmp_path / "other"), "--env-preset", "small",
                 "--env-set", "dt_s=0.25", "--demos", str(out), "--no-progress"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "flown in another env than this run's (dt_s 0.5 there, 0.25 here)" in err
    assert not (tmp_path / "other").exists()


def test_a_demo_file_whose_stream_is_bad_is_named_in_the_error(tmp_path) -> None:
    # (the stream's own checks raised without the file's name)
    path = save_demos(tmp_path / "d.npz", _toy_demos())
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["obs"][7, 3] = np.nan
    np.savez(tmp_path / "nan.npz", **arrays)
    with pytest.raises(GatetraceError, match=r"^\S*nan\.npz: demonstration observation 7 is"):
        load_demos(tmp_path / "nan.npz")


def test_demo_env_settings_are_compared_by_value() -> None:
    # (--env-set time_limit_s=60 is the small preset's 60.0: the same env, once refused as
    # "time_limit_s 60.0 there, 60 here")
    from gatetrace.env import env_preset
    from gatetrace.train.run import _check_demo_env

    toy = _toy_demos()
    recorded = json.loads(json.dumps(env_preset("small").to_dict()))  # (as the file holds it)
    demos = Demos(toy.obs, toy.actions, toy.starts, {"env": recorded})
    _check_demo_env(demos, env_preset("small", time_limit_s=60).to_dict(), "d.npz")
    with pytest.raises(GatetraceError, match=r"\(time_limit_s 60\.0 there, 61 here\)"):
        _check_demo_env(demos, env_preset("small", time_limit_s=61).to_dict(), "d.npz")
    # a flag stays a flag: true is not the number 1, nor a list of another length the same
    flag = Demos(
        toy.obs, toy.actions, toy.starts, {"env": {"random_corners": True, "corners": [1, 2]}}
    )
    with pytest.raises(GatetraceError, match="random_corners True there, 1 here"):
        _check_demo_env(flag, {"random_corners": 1, "corners": [1.0, 2.0]}, "d.npz")
    with pytest.raises(GatetraceError, match="corners"):
        _check_demo_env(flag, {"random_corners": True, "corners": [1, 2, 3]}, "d.npz")
    _check_demo_env(flag, {"random_corners": True, "corners": (1.0, 2)}, "d.npz")
