"""Follow-ups of the policy package's review: reset masks of the LSTM helpers, config ranges."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gatetrace.errors import GatetraceError
from gatetrace.policy import _lstm, lstm_with_resets

torch.set_num_threads(1)


@pytest.mark.parametrize("run", [lstm_with_resets, _lstm.masked_lstm], ids=["resets", "masked"])
def test_the_lstm_helpers_take_a_bool_reset_mask_and_refuse_other_values(run) -> None:
    """A bool mask (terminated | truncated), as the policy's forward takes, was torch's
    RuntimeError of a bool subtraction; a 2 (terminated + truncated as numbers) negated the
    state, without a word, where the forward refuses it."""
    torch.manual_seed(0)
    lstm = torch.nn.LSTM(3, 4)
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(5, 2, 3, generator=gen)
    state = (torch.randn(1, 2, 4, generator=gen), torch.randn(1, 2, 4, generator=gen))
    starts = torch.zeros(5, 2)
    starts[2, 1] = 1.0
    with torch.no_grad():
        want, (h, c) = run(lstm, x, state, starts)
        got, (h2, c2) = run(lstm, x, state, starts.bool())
        torch.testing.assert_close(got, want)
        torch.testing.assert_close((h2, c2), (h, c))
        # the reset took: sequence 1 from step 2 on is a fresh run from zeros
        fresh, _ = lstm(x[2:, 1:], (torch.zeros(1, 1, 4), torch.zeros(1, 1, 4)))
        torch.testing.assert_close(got[2:, 1:], fresh)
        for value in (2.0, 0.5, float("nan")):
            bad = starts.clone()
            bad[3, 0] = value
            with pytest.raises(GatetraceError, match=r"^episode_start must hold 1 .* or 0, got"):
                run(lstm, x, state, bad)
        with pytest.raises(GatetraceError, match=r"episode_start must be a torch\.Tensor.*numpy"):
            run(lstm, x, state, np.zeros((5, 2)))


@pytest.mark.parametrize(
    ("head_hidden", "needle"),
    [
        ((10**7,), r"head_hidden must hold integers in \[1, 65536\], got \[10000000\]"),
        ((8, 0), r"head_hidden must hold integers in \[1, 65536\], got \[8, 0\]"),
        ((4,) * 300, "head_hidden must hold at most 256 widths, got 300"),
    ],
)
def test_the_head_widths_have_the_range_of_the_other_widths(head_hidden, needle) -> None:
    """Every other width lies in [1, 65536] and the stack's depth in [0, 256]; a head width
    of 10⁷ was taken, and building the network then tried to allocate tens of GB."""
    from gatetrace.policy import PolicyConfig, policy_preset

    with pytest.raises(GatetraceError, match=needle):
        policy_preset("cpu").replace(head_hidden=head_hidden)
    with pytest.raises(GatetraceError, match=needle):
        PolicyConfig.from_dict({"head_hidden": list(head_hidden)})
    assert policy_preset("cpu").replace(head_hidden=[65536, 1]).head_hidden == (65536, 1)


def test_a_complex_observation_is_one_error_not_its_real_part() -> None:
    """The cast to float32 dropped the imaginary parts (torch warned, and the policy, the
    group encoder on its own and the SB3 extractor ran on the real parts)."""
    from gatetrace.policy import GroupEncoder, GroupGatedPolicy, policy_preset

    config = policy_preset("cpu")
    policy, encoder = GroupGatedPolicy(config), GroupEncoder(config)
    obs = torch.zeros(3, 16, dtype=torch.complex64)
    obs[:, 0] = 1j
    needle = r"^observation of dtype complex64: the policy takes real-valued observations"
    with torch.no_grad():
        with pytest.raises(GatetraceError, match=needle):
            policy(obs, policy.initial_state(3))
        with pytest.raises(GatetraceError, match=needle):
            encoder(obs)
        assert policy(obs.real, policy.initial_state(3)).value.shape == (3,)
    pytest.importorskip("stable_baselines3")
    import gymnasium as gym

    from gatetrace.policy.sb3 import GroupGatedExtractor

    extractor = GroupGatedExtractor(gym.spaces.Box(-1.0, 1.0, (16,)), config)
    with pytest.raises(GatetraceError, match=needle):
        extractor(obs)


def test_a_policy_made_in_inference_mode_steps_inside_frozen_weights() -> None:
    """Weights made inside torch.inference_mode (a policy built or loaded there) keep no
    version counter: the block's first step read it, and was torch's RuntimeError. It steps
    as the plain LSTM does, outside inference mode and in it."""
    from gatetrace.policy import GroupGatedPolicy, policy_preset

    torch.manual_seed(0)
    with torch.inference_mode():
        policy = GroupGatedPolicy(policy_preset("cpu").replace(lstm_layers=2))
    assert policy.lstm.weight_hh_l0.is_inference()
    gen = torch.Generator().manual_seed(2)
    obs = torch.randn(4, 3, 16, generator=gen)
    starts = torch.tensor([[1, 1, 1], [0, 1, 0], [0, 0, 0], [1, 0, 0]], dtype=torch.bool)
    runs = []
    for frozen, mode in (
        (False, torch.no_grad),
        (True, torch.no_grad),
        (True, torch.inference_mode),
    ):
        state, outs = policy.initial_state(3), []
        with mode():
            if frozen:
                with policy.frozen_weights():
                    for t in range(4):
                        out = policy(obs[t], state, starts[t])
                        state = out.state
                        outs.append((out.logits, *out.state))
            else:
                for t in range(4):
                    out = policy(obs[t], state, starts[t])
                    state = out.state
                    outs.append((out.logits, *out.state))
        runs.append(outs)
    for plain, fast, inference in zip(*runs, strict=True):
        for a, b, c in zip(plain, fast, inference, strict=True):
            torch.testing.assert_close(b, a)
            torch.testing.assert_close(c, a)


@pytest.mark.parametrize(
    ("kwargs", "setting"),
    [
        ({"batch_first": True}, "batch_first=True"),
        ({"bidirectional": True}, "bidirectional=True"),
        ({"proj_size": 2}, "proj_size=2"),
        ({"bias": False}, "bias=False"),
    ],
)
@pytest.mark.parametrize("run", [lstm_with_resets, _lstm.masked_lstm], ids=["resets", "masked"])
def test_an_lstm_the_masked_layer_does_not_run_is_refused_on_every_path(
    run, kwargs, setting
) -> None:
    """Without resets inside the sequence nn.LSTM itself ran it (a batch-first one read
    x [T, B, F] as [B, T, F] without a word where T = B, one without biases ran), with them
    the same call was a ValueError: whether it ran hung on the episode starts."""
    lstm = torch.nn.LSTM(3, 4, **kwargs)
    x, state = torch.randn(5, 5, 3), (torch.zeros(1, 5, 4), torch.zeros(1, 5, 4))
    for starts in (torch.zeros(5, 5), torch.eye(5)):
        with pytest.raises(GatetraceError, match=rf"^an LSTM of {setting}: the reset-masked"):
            run(lstm, x, state, starts)


def test_the_initial_state_is_float32_under_another_default_dtype() -> None:
    """initial_state took torch's default dtype: set to float64 after the policy was built,
    the forward refused the state initial_state gave it ("initial_state gives it")."""
    from gatetrace.policy import GroupGatedPolicy, policy_preset

    policy = GroupGatedPolicy(policy_preset("cpu"))
    before = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        h, c = policy.initial_state(3)
        with torch.no_grad():
            out = policy(torch.zeros(3, 16), (h, c))
    finally:
        torch.set_default_dtype(before)
    assert h.dtype == c.dtype == torch.float32 and h.data_ptr() != c.data_ptr()
    assert out.value.dtype == torch.float32 and out.value.shape == (3,)


@pytest.mark.parametrize("run", [lstm_with_resets, _lstm.masked_lstm], ids=["resets", "masked"])
def test_the_lstm_helpers_refuse_what_is_no_lstm_input_or_state(run) -> None:
    """A GRU, a NumPy input or a state that is no pair of tensors was an AttributeError."""
    lstm = torch.nn.LSTM(3, 4)
    x, state = torch.zeros(5, 2, 3), (torch.zeros(1, 2, 4), torch.zeros(1, 2, 4))
    starts = torch.zeros(5, 2)
    with pytest.raises(GatetraceError, match=r"^the LSTM must be a torch\.nn\.LSTM, got GRU"):
        run(torch.nn.GRU(3, 4), x, state, starts)
    with pytest.raises(GatetraceError, match=r"^the LSTM input must be a torch\.Tensor .*ndarray"):
        run(lstm, x.numpy(), state, starts)
    with pytest.raises(GatetraceError, match=r"^the LSTM state must be the pair \(h, c\)"):
        run(lstm, x, None, starts)
    with pytest.raises(GatetraceError, match=r"^the LSTM state must be the pair \(h, c\)"):
        run(lstm, x, (state[0].numpy(), state[1]), starts)
    assert run(lstm, x, list(state), starts)[0].shape == (5, 2, 4)


def test_the_group_encoder_on_its_own_applies_the_input_gain_as_the_policy_does() -> None:
    """On its own the encoder read the observation ungained: loaded with a gained policy's
    encoder weights, its gates for an observation were not the policy's."""
    from gatetrace.policy import GroupEncoder, GroupGatedPolicy, policy_preset

    config = policy_preset("cpu", variant="constrained").replace(
        input_gain={"goal": 20.0, "wind": 0.5}
    )
    torch.manual_seed(0)
    policy = GroupGatedPolicy(config)
    encoder = GroupEncoder(config)
    encoder.load_state_dict(policy.encoder.state_dict())
    obs = torch.randn(6, 16, generator=torch.Generator().manual_seed(3)) * 0.05
    with torch.no_grad():
        z, gates, shares, weights = encoder(obs)
        out = policy(obs, policy.initial_state(6))
    torch.testing.assert_close(gates, out.gates)
    torch.testing.assert_close(shares, out.shares)
    torch.testing.assert_close(weights, out.weights)
    # the gain is applied once inside the policy (the front's), not twice
    plain = GroupEncoder(config.replace(input_gain={}))
    plain.load_state_dict(policy.encoder.state_dict())
    gained = obs.clone()
    gained[:, 0:3] *= 20.0
    gained[:, 6:9] *= 0.5
    with torch.no_grad():
        torch.testing.assert_close(plain(gained)[1], out.gates)
        torch.testing.assert_close(plain(gained)[0], z)


def test_features_refuses_what_the_forward_refuses() -> None:
    """The public feed-forward part took a NaN observation and returned NaN gates without a
    word; it is the forward's error now, and its values are the forward's on a good one."""
    from gatetrace.policy import GroupGatedPolicy, policy_preset

    torch.manual_seed(0)
    policy = GroupGatedPolicy(policy_preset("cpu"))
    obs = torch.randn(4, 16)
    with torch.no_grad():
        _, gates, _, _ = policy.features(obs)
        out = policy(obs, policy.initial_state(4))
        torch.testing.assert_close(gates, out.gates)
        bad = obs.clone()
        bad[2, 5] = float("nan")
        with pytest.raises(GatetraceError, match=r"^observation holds 1 NaN or infinite entry"):
            policy.features(bad)
        with pytest.raises(GatetraceError, match=r"^observation of shape \(4, 15\)"):
            policy.features(obs[:, :15])
        with pytest.raises(GatetraceError, match=r"features takes \[N, D\]"):
            policy.features(obs.unsqueeze(0))


def test_the_logit_factor_may_be_a_numpy_number() -> None:
    """np.float32(2) was 'must be a positive number' (np.float64, a float, was taken)."""
    from gatetrace.policy import GroupGatedPolicy, policy_preset

    torch.manual_seed(0)
    a, b = GroupGatedPolicy(policy_preset("cpu")), GroupGatedPolicy(policy_preset("cpu"))
    b.load_state_dict(a.state_dict())
    with torch.no_grad():
        a.scale_action_logits(2.0)
        b.scale_action_logits(np.float32(2.0))
    torch.testing.assert_close(b.state_dict(), a.state_dict())
    for bad in (True, np.float32("nan"), -1.0, "2"):
        with pytest.raises(GatetraceError, match="the logit factor must be a positive number"):
            a.scale_action_logits(bad)


def test_an_sb3_policys_initial_state_is_its_lstms_dtype() -> None:
    """Sb3Policy.initial_state took torch's default dtype: under a float64 default its zeros
    were refused by the model's float32 LSTM."""
    pytest.importorskip("sb3_contrib")
    from sb3_contrib import RecurrentPPO

    from gatetrace.policy import policy_preset
    from gatetrace.policy.sb3 import GroupGatedExtractor, Sb3Policy
    from test_own_env_followups import GROUPS, Task

    config = policy_preset("cpu", groups=GROUPS)
    kwargs = {"features_extractor_class": GroupGatedExtractor,
              "features_extractor_kwargs": {"config": config}}  # fmt: skip
    model = RecurrentPPO(
        "MlpLstmPolicy", Task(True, False), n_steps=8, batch_size=8, policy_kwargs=kwargs,
        device="cpu",
    )  # fmt: skip
    wrapped = Sb3Policy(model)
    before = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        (h, c), (hv, cv) = wrapped.initial_state(2)
        assert {t.dtype for t in (h, c, hv, cv)} == {torch.float32}
        with torch.no_grad():
            wrapped(torch.zeros(2, 6, dtype=torch.float32), ((h, c), (hv, cv)))
    finally:
        torch.set_default_dtype(before)
