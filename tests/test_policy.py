"""The group-gated recurrent policy: shapes, gate ranges, group structure, LSTM resets, ONNX."""

from __future__ import annotations

import contextlib
import re

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from gatetrace.errors import GatetraceError
from gatetrace.groups import URBAN_DRONE_GROUPS, GroupSpec
from gatetrace.policy import GroupGatedPolicy, PolicyConfig, _lstm, lstm_with_resets, policy_preset
from gatetrace.policy.network import step_cache

torch.set_num_threads(1)

TINY = policy_preset("cpu").replace(
    embed_large=8, embed_small=4, gate_hidden=8, fusion_width=16, raw_width=16, trunk_width=16,
    lstm_hidden=8,
)  # fmt: skip


def _net(variant: str, seed: int = 0, config: PolicyConfig = TINY) -> GroupGatedPolicy:
    torch.manual_seed(seed)
    return GroupGatedPolicy(config.replace(variant=variant)).eval()


def test_paper_preset_is_the_papers_network() -> None:
    cfg = policy_preset("paper")
    assert cfg.embed_dims == (128, 128, 128, 128, 64, 64, 64) and sum(cfg.embed_dims) == 704
    net = GroupGatedPolicy(cfg)
    assert net.encoder.gate[0].in_features == 720 and net.encoder.gate[0].out_features == 64
    assert net.encoder.gate[2].out_features == 7
    linears = [m for m in net.trunk if isinstance(m, torch.nn.Linear)]
    assert len(linears) == 8 and all(m.in_features == m.out_features == 512 for m in linears)
    assert net.fusion[0].in_features == 1024 and net.raw_branch[0].in_features == 16
    assert net.lstm.hidden_size == 512


@pytest.mark.parametrize(
    ("changes", "needle"),
    [
        ({"gate_eps": "1e-6"}, "policy gate_eps must be a number, got '1e-6'"),
        ({"action_nvec": (2.5, 2.5)}, "policy action_nvec must be a list of integers"),
        ({"input_gain": {"goal": "2"}}, "policy input_gain must be an object of numbers"),
        ({"embed_large": True}, "policy embed_large must be an integer, got True"),
        ({"detach_critic": "false"}, "policy detach_critic must be true or false"),
        (
            {"groups": [(0, 16)]},
            "policy groups must be a GroupSpec (GroupSpec.from_sizes(names, sizes)) or its "
            "{name: [start, stop]} map, got [(0, 16)]",
        ),
        ({"groups": "goal:3"}, "policy groups must be a GroupSpec"),
        ({"groups": {"goal": [0, 3.5]}}, "observation group 'goal' must be"),
    ],
)
def test_config_built_directly_checks_its_types(changes, needle) -> None:
    # (each was a TypeError or AttributeError, or accepted: a gain of '2', 2.5 choices)
    with pytest.raises(GatetraceError, match=re.escape(needle)):
        PolicyConfig(**changes)


def test_config_takes_the_json_forms_of_its_fields() -> None:
    config = PolicyConfig(
        groups=URBAN_DRONE_GROUPS.to_dict(), head_hidden=[8], action_nvec=[3, 3, 3]
    )
    assert config == PolicyConfig(head_hidden=(8,))  # the same config as from_dict builds
    assert isinstance(config.groups, GroupSpec) and config.action_nvec == (3, 3, 3)
    assert policy_preset("cpu", groups={"a": [0, 4], "b": [4, 16]}).groups.names == ("a", "b")


@pytest.mark.parametrize("variant", ["unconstrained", "constrained", "ungated"])
def test_output_shapes_step_and_sequence(variant: str) -> None:
    net = _net(variant)
    out = net(torch.randn(5, 16), net.initial_state(5))
    assert out.logits.shape == (5, 3, 3) and out.value.shape == (5,)
    assert out.gates.shape == out.shares.shape == out.weights.shape == (5, 7)
    assert out.state[0].shape == (1, 5, 8)
    seq = net(torch.randn(4, 5, 16), net.initial_state(5), torch.zeros(4, 5))
    assert seq.logits.shape == (4, 5, 3, 3) and seq.gates.shape == (4, 5, 7)


_NETS = {v: _net(v) for v in ("unconstrained", "constrained", "ungated")}


@given(st.integers(0, 2**31 - 1), st.floats(0.1, 30.0))
def test_gate_ranges(seed: int, scale: float) -> None:
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(16, 16, generator=gen) * scale
    with torch.no_grad():
        unc, con, ung = (n(obs, n.initial_state(16)) for n in _NETS.values())
    # unconstrained: β = g ∈ (0, 1), no sum constraint; shares sum to one
    assert torch.all(unc.gates > 0) and torch.all(unc.gates < 1)
    torch.testing.assert_close(unc.weights, unc.gates)
    torch.testing.assert_close(unc.shares.sum(-1), torch.ones(16), atol=1e-5, rtol=0)
    # constrained: the weights applied in the forward pass sum to one
    torch.testing.assert_close(con.weights.sum(-1), torch.ones(16), atol=1e-5, rtol=0)
    assert torch.all(con.weights > 0)
    # ungated: β = 1
    assert torch.all(ung.weights == 1) and torch.all(ung.gates == 1)


def test_group_encoders_are_separate() -> None:
    # Changing only group k's observation changes only embedding block k (before gating).
    net = _net("ungated")
    enc = net.encoder
    obs = torch.randn(3, 16)
    base = enc.encoders(obs)
    for k, group in enumerate(URBAN_DRONE_GROUPS):
        moved = obs.clone()
        moved[:, group.slice] += 1.0
        diff = (enc.encoders(moved) - base).abs().sum(0)
        changed = torch.nonzero(diff > 0).flatten()
        inside = torch.arange(enc.embed_dim)[enc.embed_slices[k]]
        assert changed.numel() > 0, f"moving group {group.name} changed no embedding"
        assert set(changed.tolist()) <= set(inside.tolist())


def test_gates_scale_their_embeddings() -> None:
    net = _net("unconstrained")
    obs = torch.randn(4, 16)
    z_raw = net.encoder.encoders(obs)
    z, gates, _, _ = net.encoder(obs)
    for k, sl in enumerate(net.encoder.embed_slices):
        torch.testing.assert_close(z[:, sl], z_raw[:, sl] * gates[:, k : k + 1])


def _per_step_loop(lstm, x, state, starts):
    """Reference: ``lstm`` one step at a time with ``state *= (1 − start)`` before each step."""
    h, c = state
    outs = []
    for t in range(x.shape[0]):
        keep = (1 - starts[t]).view(1, -1, 1)
        o, (h, c) = lstm(x[t : t + 1], (h * keep, c * keep))
        outs.append(o)
    return torch.cat(outs), (h, c)


def test_lstm_state_reset_at_episode_start() -> None:
    torch.manual_seed(0)
    lstm = torch.nn.LSTM(3, 4)
    x = torch.randn(6, 2, 3)
    state = (torch.randn(1, 2, 4), torch.randn(1, 2, 4))
    starts = torch.zeros(6, 2)
    starts[3, 0] = 1.0  # env 0 starts a new episode at t = 3
    out, _ = lstm_with_resets(lstm, x, state, starts)
    torch.testing.assert_close(out, _per_step_loop(lstm, x, state, starts)[0])
    # after the reset, env 0's outputs equal a fresh run from zeros on x[3:]
    fresh, _ = lstm(x[3:, :1], (torch.zeros(1, 1, 4), torch.zeros(1, 1, 4)))
    torch.testing.assert_close(out[3:, :1], fresh)
    # env 1 never reset: equal to the plain LSTM from the given state
    plain, _ = lstm(x[:, 1:], (state[0][:, 1:], state[1][:, 1:]))
    torch.testing.assert_close(out[:, 1:], plain)


def test_sequence_forward_equals_stepwise() -> None:
    net = _net("unconstrained")
    obs = torch.randn(5, 3, 16)
    starts = torch.zeros(5, 3)
    starts[2, 1] = 1.0
    with torch.no_grad():
        seq = net(obs, net.initial_state(3), starts)
        state = net.initial_state(3)
        for t in range(5):
            step = net(obs[t], state, starts[t])
            state = step.state
            torch.testing.assert_close(step.logits, seq.logits[t])
            torch.testing.assert_close(step.gates, seq.gates[t])


def test_any_grouping_works() -> None:
    groups = GroupSpec.from_sizes(("a", "b"), (2, 5))
    net = GroupGatedPolicy(TINY.replace(groups=groups, action_nvec=(3, 3)))
    out = net(torch.randn(4, 7), net.initial_state(4))
    assert out.gates.shape == (4, 2) and out.logits.shape == (4, 2, 3)


def test_config_errors_name_the_field() -> None:
    with pytest.raises(GatetraceError, match="variant"):
        policy_preset("cpu", variant="sideways")
    with pytest.raises(GatetraceError, match="trunk_width"):
        TINY.replace(trunk_width=0)
    with pytest.raises(GatetraceError, match="preset"):
        policy_preset("gpu")
    with pytest.raises(GatetraceError, match="unknown policy config"):
        PolicyConfig.from_dict({"widht": 3})
    assert PolicyConfig.from_dict(TINY.to_dict()) == TINY


@pytest.mark.parametrize("variant", ["unconstrained", "constrained", "ungated"])
def test_onnx_matches_torch(tmp_path, variant: str) -> None:
    ort = pytest.importorskip("onnxruntime")
    from gatetrace.policy.export import export_onnx

    net = _net(variant)
    path = export_onnx(net, tmp_path / "m.onnx")
    sess = ort.InferenceSession(str(path))
    obs = torch.randn(7, 16)
    h, c = torch.randn(1, 7, 8), torch.randn(1, 7, 8)
    got = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, {
        "obs": obs.numpy(), "h": h.numpy(), "c": c.numpy()}), strict=True))  # fmt: skip
    with torch.no_grad():
        ref = net(obs, (h, c))
    for name in ("logits", "value", "gates", "shares", "weights"):
        np.testing.assert_allclose(got[name], getattr(ref, name).numpy(), atol=1e-5, rtol=1e-4)
    np.testing.assert_allclose(got["h_out"], ref.state[0].numpy(), atol=1e-5, rtol=1e-4)


def test_onnx_export_of_something_else_than_the_policy_is_one_error(tmp_path) -> None:
    from gatetrace.policy.export import export_onnx

    net = GroupGatedPolicy(policy_preset("cpu"))
    # (the network's encoder, or an SB3 policy, was an AttributeError inside the exporter)
    with pytest.raises(GatetraceError, match=r"^export_onnx takes a GroupGatedPolicy .*got Group"):
        export_onnx(net.encoder, tmp_path / "m.onnx")
    assert not (tmp_path / "m.onnx").exists()


def test_onnx_export_leaves_the_policy_as_it_was(tmp_path) -> None:
    from gatetrace.policy.export import export_onnx

    net = GroupGatedPolicy(policy_preset("cpu")).train()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    export_onnx(net, tmp_path / "m.onnx")
    # (it put the caller's policy, and every module in it, in eval mode)
    assert net.training and all(m.training for m in net.modules())
    assert all(torch.equal(v, before[k]) for k, v in net.state_dict().items())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_onnx_export_of_a_policy_on_a_gpu_matches_its_cpu_copy(tmp_path) -> None:
    from gatetrace.policy.export import export_onnx

    net = GroupGatedPolicy(policy_preset("cpu"))
    cpu = export_onnx(net, tmp_path / "cpu.onnx").read_bytes()
    gpu = export_onnx(net.cuda(), tmp_path / "gpu.onnx").read_bytes()
    assert gpu == cpu and next(net.parameters()).is_cuda


def test_the_same_policy_exports_the_same_onnx_bytes(tmp_path) -> None:
    """Two runs of one training write the same model.onnx (docs/training.md): the exporter
    records no path of its own and no time."""
    from gatetrace.policy.export import export_onnx

    net = _net("unconstrained")
    a = export_onnx(net, tmp_path / "a" / "model.onnx").read_bytes()
    b = export_onnx(net, tmp_path / "b" / "other.onnx").read_bytes()
    assert a == b


@pytest.mark.parametrize("variant", ["unconstrained", "constrained", "ungated"])
def test_onnx_steps_follow_torch_over_episodes_for_an_own_grouping(tmp_path, variant) -> None:
    # a grouping of one's own (3 groups, 7 entries, 2 × 2 actions, 2 LSTM layers), stepped
    # through several steps with episode starts in the middle (h, c zeroed as documented)
    ort = pytest.importorskip("onnxruntime")
    from gatetrace.policy.export import ONNX_INPUTS, ONNX_OUTPUTS, export_onnx

    groups = GroupSpec.from_sizes(("b", "a", "c"), (2, 4, 1))
    config = TINY.replace(groups=groups, action_nvec=(2, 2), lstm_layers=2, head_hidden=(6,))
    net = _net(variant, config=config)
    sess = ort.InferenceSession(str(export_onnx(net, tmp_path / "m.onnx")))
    # the declared shapes are the documented ones, sizes and all (the exporter left A, n and
    # the ungated variant's K symbolic: 'Reshapelogits_dim_1', 'ConstantOfShapegates_dim_1')
    declared = {v.name: v.shape for v in (*sess.get_inputs(), *sess.get_outputs())}
    assert tuple(declared) == ONNX_INPUTS + ONNX_OUTPUTS
    k = (2, "batch", 8)
    assert declared == {
        "obs": ["batch", 7], "h": list(k), "c": list(k), "logits": ["batch", 2, 2],
        "value": ["batch"], "gates": ["batch", 3], "shares": ["batch", 3],
        "weights": ["batch", 3], "h_out": list(k), "c_out": list(k),
    }  # fmt: skip
    gen = torch.Generator().manual_seed(1)
    steps, batch = 6, 5
    obs = torch.randn(steps, batch, 7, generator=gen)
    starts = (torch.rand(steps, batch, generator=gen) < 0.3).float()
    starts[0] = 1.0
    starts[3, 1] = 1.0  # at least one start inside the sequence
    with torch.no_grad():
        ref = net(obs, net.initial_state(batch), starts)
    h = c = np.zeros((2, batch, 8), np.float32)
    for t in range(steps):
        keep = (1.0 - starts[t].numpy())[None, :, None].astype(np.float32)
        feed = {"obs": obs[t].numpy(), "h": h * keep, "c": c * keep}
        got = dict(zip(ONNX_OUTPUTS, sess.run(list(ONNX_OUTPUTS), feed), strict=True))
        for name in ("logits", "value", "gates", "shares", "weights"):
            want = getattr(ref, name)[t].numpy()
            np.testing.assert_allclose(got[name], want, atol=1e-5, rtol=1e-4, err_msg=name)
        h, c = got["h_out"], got["c_out"]
    np.testing.assert_allclose(h, ref.state[0].numpy(), atol=1e-5, rtol=1e-4)
    np.testing.assert_allclose(c, ref.state[1].numpy(), atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled-steps", "torch-steps"])
@pytest.mark.parametrize(("seed", "hidden"), [(0, 4), (1, 4), (2, 5)])
def test_lstm_resets_match_a_per_step_loop_for_any_pattern(
    seed: int, hidden: int, compiled: bool, monkeypatch
) -> None:
    # a small float32 layer on the CPU runs the masked layer's compiled step loops; the PyTorch
    # step loop (larger layers, bfloat16, GPUs) must give the same results
    if not compiled:
        monkeypatch.setattr(_lstm, "KERNEL_MAX_HIDDEN", 0)
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    lstm = torch.nn.LSTM(3, hidden, num_layers=2)
    assert _lstm.compiled_steps(torch.zeros(1), hidden, torch.float32) is compiled
    steps, batch = 9, 5
    x = torch.randn(steps, batch, 3, generator=gen)
    state = tuple(torch.randn(2, batch, hidden, generator=gen) for _ in range(2))
    starts = (torch.rand(steps, batch, generator=gen) < 0.3).float()  # includes t = 0 starts
    out, (hn, cn) = lstm_with_resets(lstm, x, state, starts)
    ref, (h, c) = _per_step_loop(lstm, x, state, starts)
    torch.testing.assert_close(out, ref)
    torch.testing.assert_close(hn, h)
    torch.testing.assert_close(cn, c)
    # gradients flow to the inputs through the packed path
    xg = x.clone().requires_grad_(True)
    lstm_with_resets(lstm, xg, state, starts)[0].sum().backward()
    assert xg.grad is not None and bool(torch.isfinite(xg.grad).all())
    # the hand-written backward pass: the same gradients as autograd through the per-step loop,
    # for the inputs, the initial state and every LSTM weight, from the outputs and final state
    weight = torch.randn(steps, batch, hidden, generator=gen)
    grads = []
    for fast in (False, True):
        lstm.zero_grad()
        xg = x.clone().requires_grad_(True)
        s0 = tuple(s.clone().requires_grad_(True) for s in state)
        run = lstm_with_resets if fast else _per_step_loop
        out_k, (hk, ck) = run(lstm, xg, s0, starts)
        ((out_k * weight).sum() + (hk * ck).sum()).backward()
        grads.append(
            [xg.grad, s0[0].grad, s0[1].grad] + [p.grad.clone() for p in lstm.parameters()]
        )
    for slow_grad, fast_grad in zip(*grads, strict=True):
        torch.testing.assert_close(fast_grad, slow_grad)


def test_input_gain_scales_its_group_before_the_network() -> None:
    gained = TINY.replace(input_gain={"goal": 20.0})
    assert PolicyConfig.from_dict(gained.to_dict()) == gained
    a, b = _net("unconstrained", config=gained), _net("unconstrained", config=TINY)
    b.load_state_dict(a.state_dict())
    obs = torch.randn(5, 16)
    scaled = obs.clone()
    scaled[:, 0:3] *= 20.0
    state = b.initial_state(5)
    with torch.no_grad():
        torch.testing.assert_close(a(obs, state).logits, b(scaled, state).logits)
    with pytest.raises(GatetraceError, match="input_gain names unknown group"):
        TINY.replace(input_gain={"altitude": 2.0})
    with pytest.raises(GatetraceError, match="input_gain values must lie in"):
        TINY.replace(input_gain={"goal": 0.0})


def test_detached_critic_keeps_values_and_trains_only_its_head() -> None:
    detached = TINY.replace(detach_critic=True)
    assert PolicyConfig.from_dict(detached.to_dict()) == detached
    a, b = _net("unconstrained", config=detached), _net("unconstrained", config=TINY)
    b.load_state_dict(a.state_dict())
    obs = torch.randn(6, 3, 16)
    starts = torch.zeros(6, 3)
    outs = [net(obs, net.initial_state(3), starts) for net in (a, b)]
    torch.testing.assert_close(outs[0].value, outs[1].value)
    head = {id(p) for p in a.value_head.parameters()}
    for net, out in zip((a, b), outs, strict=True):
        net.zero_grad()
        out.value.square().mean().backward()
    # detached: only the value head has gradients; shared: the LSTM gets them as well
    for p in a.parameters():
        assert (p.grad is not None and p.grad.abs().sum() > 0) == (id(p) in head)
    assert b.lstm.weight_hh_l0.grad.abs().sum() > 0
    with pytest.raises(GatetraceError, match="detach_critic must be true or false"):
        TINY.replace(detach_critic="yes")


@pytest.mark.parametrize("layers", [1, 2])
def test_frozen_weights_steps_match_the_plain_lstm(layers: int) -> None:
    net = _net("unconstrained", config=TINY.replace(lstm_layers=layers))
    gen = torch.Generator().manual_seed(3)
    obs = torch.randn(6, 5, 16, generator=gen)
    starts = (torch.rand(6, 5, generator=gen) < 0.3).float()
    with torch.no_grad():
        runs = []
        for frozen in (False, True):
            state, outs = net.initial_state(5), []
            with net.frozen_weights() if frozen else contextlib.nullcontext():
                for t in range(6):
                    out = net(obs[t], state, starts[t])
                    state = out.state
                    outs.append((out.logits, out.value, *out.state))
            runs.append(outs)
    for plain, fast in zip(*runs, strict=True):
        for a, b in zip(plain, fast, strict=True):
            torch.testing.assert_close(b, a)
    assert step_cache(net.lstm) is None  # the copies go with the block


def test_frozen_weights_copies_follow_the_weights_nest_and_stay_in_the_block() -> None:
    import copy

    torch.manual_seed(0)
    net = GroupGatedPolicy(policy_preset("cpu"))
    x, st, s = torch.rand(3, 16), net.initial_state(3), torch.ones(3)

    def h() -> torch.Tensor:
        with torch.no_grad():
            return net(x, st, s).state[0]

    other = GroupGatedPolicy(net.config).state_dict()
    with net.frozen_weights():
        h()  # the copies are made
        net.load_state_dict(other)  # weights written in place: the copies are remade
        inside = h()
        opt = torch.optim.Adam(net.parameters(), lr=1e-2, foreach=True)
        net(x[None].repeat(4, 1, 1), st).value.sum().backward()
        opt.step()
        stepped = h()
        with net.frozen_weights():  # nested: shares the copies, leaves them to the outer block
            torch.testing.assert_close(h(), stepped)
        assert step_cache(net.lstm) is not None
        clone = copy.deepcopy(net)
    ref = GroupGatedPolicy(net.config)
    ref.load_state_dict(other)
    with torch.no_grad():
        torch.testing.assert_close(inside, ref(x, st, s).state[0])  # the loaded weights'
    torch.testing.assert_close(stepped, h())  # the same as outside any block
    assert step_cache(net.lstm) is None and step_cache(clone.lstm) is None


@pytest.mark.skipif(
    not torch.ops.mkldnn._is_mkldnn_bf16_supported(), reason="no bfloat16 matrix instructions"
)
def test_frozen_weights_steps_match_the_masked_lstm_in_bfloat16() -> None:
    """Under bfloat16 autocast the single steps use bfloat16 copies of the weights: the same
    products as the masked layer, so the same numbers."""
    net = _net("unconstrained", config=TINY.replace(lstm_layers=2))
    gen = torch.Generator().manual_seed(4)
    obs = torch.randn(6, 5, 16, generator=gen)
    starts = (torch.rand(6, 5, generator=gen) < 0.3).float()
    runs = []
    for frozen in (False, True):
        state, outs = net.initial_state(5), []
        block = net.frozen_weights() if frozen else contextlib.nullcontext()
        with torch.no_grad(), block, torch.autocast("cpu", dtype=torch.bfloat16):
            for t in range(6):
                out = net(obs[t], state, starts[t])
                state = out.state
                outs.append((out.logits, out.value, *out.state))
            if frozen:
                assert (0, torch.bfloat16) in step_cache(net.lstm)
        runs.append(outs)
    for plain, fast in zip(*runs, strict=True):
        for a, b in zip(plain, fast, strict=True):
            assert a.dtype == b.dtype == torch.float32
            torch.testing.assert_close(b, a)


def test_scaled_action_logits_keep_the_most_likely_actions() -> None:
    net = _net("unconstrained")
    obs = torch.randn(7, 16, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        before = net(obs, net.initial_state(7)).logits
        net.scale_action_logits(4.0)
        after = net(obs, net.initial_state(7)).logits
    torch.testing.assert_close(after, 4.0 * before)
    with pytest.raises(GatetraceError, match="logit factor must be a positive number"):
        net.scale_action_logits(0.0)


def test_frozen_weights_leave_training_steps_alone() -> None:
    net = _net("unconstrained")
    obs = torch.randn(4, 16)
    with net.frozen_weights():
        out = net(obs, net.initial_state(4))  # gradients enabled: the differentiable path
        out.value.sum().backward()
    assert net.lstm.weight_hh_l0.grad is not None
    # a later block sees weights changed in between
    with torch.no_grad():
        with net.frozen_weights():
            before = net(obs, net.initial_state(4)).value
        net.lstm.weight_ih_l0.mul_(2.0)
        with net.frozen_weights():
            after = net(obs, net.initial_state(4)).value
        torch.testing.assert_close(after, net(obs, net.initial_state(4)).value)
    assert not torch.equal(before, after)


def test_bad_observations_and_states_are_one_clear_error() -> None:
    policy = GroupGatedPolicy(policy_preset("cpu"))
    state = policy.initial_state(3)
    obs = torch.zeros(3, 16)
    with torch.no_grad():
        ok = policy(obs, state)
        obs[1, 7] = float("nan")
        with pytest.raises(
            GatetraceError,
            match=r"1 NaN or infinite entry, the first at index \(1, 7\) \(entry 7, group "
            r"'wind', entries \[6, 9\)\); the policy",
        ):
            policy(obs, state)
        obs[2, 0] = float("inf")
        with pytest.raises(GatetraceError, match=r"holds 2 NaN or infinite entries, the first at"):
            policy(obs, state)
        obs[1, 7] = obs[2, 0] = 0.0
        with pytest.raises(GatetraceError, match="covers 16 entries"):
            policy(torch.zeros(3, 15), state)
        with pytest.raises(GatetraceError, match=r"must be a torch\.Tensor, got numpy\.ndarray"):
            policy(np.zeros((3, 16), dtype=np.float32), state)
        with pytest.raises(GatetraceError, match="covers 16 entries"):
            policy(torch.zeros(16), state)
        with pytest.raises(GatetraceError, match="recurrent state"):
            policy(torch.zeros(4, 16), state)
        with pytest.raises(GatetraceError, match="episode_start of shape"):
            policy(torch.zeros(3, 16), state, torch.zeros(4))
        # a float64 observation runs like its float32 copy (the reset mask is float32)
        twice = policy(torch.zeros(3, 16, dtype=torch.float64), state, torch.ones(3))
        np.testing.assert_allclose(twice.value, policy(torch.zeros(3, 16), state).value)
    assert ok.value.shape == (3,)


def test_a_state_or_episode_start_of_another_kind_is_one_clear_error() -> None:
    # (a numpy episode_start, the done flags of a Gymnasium loop, was an AttributeError; a
    # missing state a TypeError; a float64 state a RuntimeError deep in the LSTM kernel)
    policy = GroupGatedPolicy(TINY)
    state, obs = policy.initial_state(3), torch.zeros(3, 16)
    with torch.no_grad():
        with pytest.raises(GatetraceError, match=r"episode_start must be a torch\.Tensor.*numpy"):
            policy(obs, state, np.zeros(3))
        with pytest.raises(GatetraceError, match=r"state must be the pair \(h, c\).*NoneType"):
            policy(obs, None)
        with pytest.raises(GatetraceError, match=r"state must be the pair \(h, c\).*ndarray"):
            policy(obs, (np.zeros((1, 3, 8)), np.zeros((1, 3, 8))))
        with pytest.raises(GatetraceError, match=r"dtypes torch\.float64.*float32"):
            policy(obs, (state[0].double(), state[1].double()))
        with policy.frozen_weights(), pytest.raises(GatetraceError, match="float32"):
            policy(obs, (state[0].double(), state[1].double()))
        assert policy(obs, list(state), torch.zeros(3, dtype=torch.bool)).value.shape == (3,)


def test_a_bad_logit_factor_or_batch_size_is_one_clear_error() -> None:
    # (a string factor was a TypeError from a comparison; a batch of -1 or 2.5 a torch error)
    policy = GroupGatedPolicy(TINY)
    for factor in ("2", None, float("nan"), 0.0):
        with pytest.raises(GatetraceError, match="the logit factor must be a positive number"):
            policy.scale_action_logits(factor)
    for batch in (-1, 2.5, "4", True):
        with pytest.raises(GatetraceError, match="batch must be a whole number"):
            policy.initial_state(batch)
    assert policy.initial_state(np.int64(2))[0].shape == (1, 2, 8)


def test_lstm_with_resets_refuses_a_reset_mask_of_one_column_on_every_path() -> None:
    # without resets after the first step nn.LSTM ran and broadcast the mask; with them the
    # masked layer refused it
    lstm = torch.nn.LSTM(3, 4)
    x, state = torch.randn(5, 2, 3), (torch.zeros(1, 2, 4), torch.zeros(1, 2, 4))
    for starts in (torch.zeros(5, 1), torch.ones(5, 1)):
        with pytest.raises(GatetraceError, match=r"episode_start of shape \(5, 1\); expected"):
            lstm_with_resets(lstm, x, state, starts)
    with pytest.raises(GatetraceError, match=r"state of shapes \(\(1, 1, 4\)"):
        lstm_with_resets(lstm, x, (state[0][:, :1], state[1][:, :1]), torch.zeros(5, 2))


@given(
    variant=st.sampled_from(["unconstrained", "constrained", "ungated"]),
    sizes=st.lists(st.integers(1, 5), min_size=1, max_size=4),
    widths=st.lists(st.integers(1, 9), min_size=6, max_size=6),
    layers=st.lists(st.integers(1, 3), min_size=3, max_size=3),
    trunk_depth=st.integers(0, 3),
    head_hidden=st.lists(st.integers(1, 6), max_size=2),
    choices=st.integers(2, 4),
    axes=st.integers(1, 3),
)
def test_the_weight_count_from_the_shape_is_the_networks(
    variant, sizes, widths, layers, trunk_depth, head_hidden, choices, axes
) -> None:
    # (what a run checks against the memory before it builds the network)
    stops = np.cumsum(sizes)
    groups = {
        f"g{i}": [int(b - s), int(b)] for i, (s, b) in enumerate(zip(sizes, stops, strict=True))
    }
    embed_large, embed_small, gate_hidden, fusion, raw, trunk = widths
    config = PolicyConfig.from_dict({
        "groups": groups, "variant": variant, "embed_large": embed_large,
        "embed_small": embed_small, "gate_hidden": gate_hidden, "fusion_width": fusion,
        "raw_width": raw, "trunk_width": trunk, "trunk_depth": trunk_depth,
        "lstm_hidden": embed_large + 1, "encoder_layers": layers[0], "fusion_layers": layers[1],
        "lstm_layers": layers[2], "head_hidden": head_hidden, "action_nvec": [choices] * axes,
    })  # fmt: skip
    net = GroupGatedPolicy(config)
    masks = sum(b.numel() for name, b in net.named_buffers() if name.endswith(".mask"))
    assert config.num_weights == sum(p.numel() for p in net.parameters()) + masks


def test_paper_preset_every_layer_shape_and_the_parameter_count_by_hand() -> None:
    # SPEC §5 / paper eq. 3–23, layer by layer ([out, in] weights, then biases):
    #   encoders: one block-diagonal map 16 → 704 (blocks 3→128 ×4, 1→64, 2→64, 1→64)
    #   gate: [Z; o] 720 → 64 (ReLU) → 7;  gated Z 704 → 512 → 512;  raw o 16 → 512
    #   fusion 1024 → 512;  8 × (512 → 512);  LSTM 512 → 512;  heads 512 → 3·3 and 512 → 1
    lstm = {f"lstm.{k}_l0": (2048, 512) for k in ("weight_ih", "weight_hh")}
    lstm |= {f"lstm.{k}_l0": (2048,) for k in ("bias_ih", "bias_hh")}
    want = {
        "encoder.encoders.0.weight": (704, 16), "encoder.encoders.0.bias": (704,),
        "encoder.gate.0.weight": (64, 720), "encoder.gate.0.bias": (64,),
        "encoder.gate.2.weight": (7, 64), "encoder.gate.2.bias": (7,),
        "group_branch.0.weight": (512, 704), "group_branch.0.bias": (512,),
        "group_branch.2.weight": (512, 512), "group_branch.2.bias": (512,),
        "raw_branch.0.weight": (512, 16), "raw_branch.0.bias": (512,),
        "fusion.0.weight": (512, 1024), "fusion.0.bias": (512,),
        **{f"trunk.{2 * i}.{k}": s for i in range(8) for k, s in (("weight", (512, 512)),
                                                                   ("bias", (512,)))},
        **lstm,
        "policy_head.1.weight": (9, 512), "policy_head.1.bias": (9,),
        "value_head.1.weight": (1, 512), "value_head.1.bias": (1,),
    }  # fmt: skip
    net = GroupGatedPolicy(policy_preset("paper"))
    assert {k: tuple(p.shape) for k, p in net.named_parameters()} == want
    assert isinstance(net.encoder.gate[1], torch.nn.ReLU)
    # the encoder blocks: 4·3·128 + (1 + 2 + 1)·64 = 1,792 of the 704·16 = 11,264 entries
    mask = net.encoder.encoders[0].mask
    assert int(mask.sum()) == 1792
    for k, group in enumerate(URBAN_DRONE_GROUPS):
        block = mask[net.encoder.embed_slices[k]]
        assert bool(block[:, group.slice].all()) and int(block.sum()) == block.shape[0] * group.size
    # count by hand: encoders 11,264 + 704 = 11,968; gate 46,144 + 455 = 46,599;
    # gated branch 360,960 + 262,656 = 623,616; raw 8,704; fusion 524,800;
    # stack 8 · 262,656 = 2,101,248; LSTM 4·512·(512 + 512) + 2·2,048 = 2,101,248;
    # heads 4,617 + 513 = 5,130.  Sum 5,423,313; ungated, without the gate, 5,376,714
    assert sum(p.numel() for p in net.parameters()) == 5_423_313
    ungated = GroupGatedPolicy(policy_preset("paper", variant="ungated"))
    assert ungated.encoder.gate is None
    assert sum(p.numel() for p in ungated.parameters()) == 5_376_714


@pytest.mark.parametrize("variant", ["unconstrained", "constrained", "ungated"])
def test_the_forward_pass_is_eq_3_to_23_in_order(variant: str) -> None:
    # Recompute one step from the modules' weights: z_k = ReLU(W_k o_k + b_k) (eq. 3),
    # g = σ(W2 ReLU(W1 [Z; o] + b1) + b2) (eq. 6–9), β = g, g/(Σg + ε) or 1 (eq. 10–11),
    # z'_k = β_k z_k (eq. 12–13), fusion of the gated and raw branches, the stack, the LSTM and
    # the two heads (eq. 15–23); shares p = g/(Σg + ε) (eq. 14) whatever the variant.
    net = _net(variant, seed=2)
    enc, eps = net.encoder, TINY.gate_eps
    obs = torch.randn(5, 16)
    state = (torch.randn(1, 5, 8), torch.randn(1, 5, 8))
    with torch.no_grad():
        out = net(obs, state)
        w, b = enc.encoders[0].weight, enc.encoders[0].bias
        z = torch.cat([
            torch.relu(obs[:, g.slice] @ w[sl, g.slice].t() + b[sl])
            for g, sl in zip(URBAN_DRONE_GROUPS, enc.embed_slices, strict=True)
        ], dim=-1)  # fmt: skip
        if variant == "ungated":
            gates = torch.ones(5, 7)
            beta = gates
        else:
            l1, l2 = enc.gate[0], enc.gate[2]
            hidden = torch.relu(torch.cat([z, obs], dim=-1) @ l1.weight.t() + l1.bias)
            gates = torch.sigmoid(hidden @ l2.weight.t() + l2.bias)
            beta = (
                gates / (gates.sum(-1, keepdim=True) + eps) if variant == "constrained" else gates
            )
        gated = torch.cat(
            [z[:, sl] * beta[:, k : k + 1] for k, sl in enumerate(enc.embed_slices)], -1
        )
        x = net.fusion(torch.cat([net.group_branch(gated), net.raw_branch(obs)], dim=-1))
        h, new_state = net.lstm(net.trunk(x).unsqueeze(0), state)
        logits = net.policy_head(h[0]).view(5, 3, 3)
        value = net.value_head(h[0]).view(5)
    torch.testing.assert_close(out.gates, gates)
    torch.testing.assert_close(out.weights, beta)
    torch.testing.assert_close(out.shares, gates / (gates.sum(-1, keepdim=True) + eps))
    torch.testing.assert_close(out.logits, logits)
    torch.testing.assert_close(out.value, value)
    torch.testing.assert_close(out.state[0], new_state[0])
    torch.testing.assert_close(out.state[1], new_state[1])
    # separate heads (eq. 23): the two share no weight
    assert not {id(p) for p in net.policy_head.parameters()} & {
        id(p) for p in net.value_head.parameters()
    }
