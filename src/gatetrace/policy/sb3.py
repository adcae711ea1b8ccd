"""The group-gated encoder as a Stable-Baselines3 features extractor.

Features: group encoders and gate (eq. 3–13), the gated-embedding branch and the raw branch
(eq. 15–17) and their fusion (eq. 18–19): ``obs [B, D]`` → ``[B, fusion_width]``. SB3's own
policy and value MLPs (``net_arch``) follow; the LSTM and the deep stack are left to the SB3
algorithm (e.g. sb3-contrib's RecurrentPPO adds its LSTM after this extractor).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import torch

try:
    from stable_baselines3.common.policies import BasePolicy
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
except ImportError as exc:  # (not one of gatetrace's dependencies: say how to get it)
    raise ImportError(
        "gatetrace.policy.sb3 needs Stable-Baselines3, which gatetrace does not install: "
        "pip install stable-baselines3 (and sb3-contrib for RecurrentPPO)"
    ) from exc

from gatetrace.errors import GatetraceError
from gatetrace.policy.config import (
    PolicyConfig,
    action_space_hint,
    flatten_hint,
    policy_preset,
    space_text,
)
from gatetrace.policy.network import _FrontMixin, check_observation

__all__ = ["GroupGatedExtractor", "Sb3Policy"]


class GroupGatedExtractor(_FrontMixin, BaseFeaturesExtractor):
    """SB3 ``BaseFeaturesExtractor`` with one encoder and one gate per observation group.

    Args:
        observation_space: a flat Box whose length equals the grouping's ``obs_dim``.
        config: widths, grouping and gate variant (default: the ``cpu`` preset); also its
            ``to_dict()`` form (as a hyperparameter file holds it), a map of some of its
            fields (the others the ``cpu`` preset's) or a preset name.

    After each forward, ``last_gates``, ``last_shares`` and ``last_weights`` (``[B, K]``) hold
    the gates of that batch (detached), for recording priority traces with SB3 models.
    """

    def __init__(
        self,
        observation_space: gym.spaces.Box,
        config: PolicyConfig | Mapping[str, Any] | str | None = None,
    ):
        config = _extractor_config(config)
        flat = isinstance(observation_space, gym.spaces.Box) and len(observation_space.shape) == 1
        if not flat or observation_space.shape != (config.obs_dim,):
            # (a Dict, Tuple or Discrete space, or a Box of 2-D shape, was told that its
            # "shape" did not match the grouping's length, which a (2, 3) Box of 6 matched)
            what = (
                f"it does not match the grouping's {config.obs_dim} entries"
                if flat
                else f"it is not a flat Box ({flatten_hint(observation_space)})"
            )
            raise GatetraceError(
                f"observation space {space_text(observation_space)}; {what}: the extractor "
                f"takes a flat Box of {config.obs_dim} entries, grouped by config.groups (give "
                "features_extractor_kwargs a config of your grouping, policy_preset(name, "
                "groups=GroupSpec...))"
            )
        super().__init__(observation_space, features_dim=config.fusion_width)
        self.config = config
        self._init_front(config)  # the same front as GroupGatedPolicy's, input gain included
        self.last_gates: torch.Tensor | None = None
        self.last_shares: torch.Tensor | None = None
        self.last_weights: torch.Tensor | None = None

    def apply(self, fn: Callable[[torch.nn.Module], None]) -> GroupGatedExtractor:
        """``nn.Module.apply``, except SB3's orthogonal ``init_weights``: with ``ortho_init``,
        its default, SB3's actor-critic policies re-initialise every ``nn.Linear`` of the
        features extractor with gain √2, which made the gate's output layer (gain 0.1, g ≈ 0.5
        at start) 14 times larger, so that an untrained model's gates spread over 0.02–0.97;
        the extractor keeps the initialisation of :class:`GroupGatedPolicy`'s front."""
        if getattr(fn, "func", None) is BasePolicy.init_weights:
            return self
        return super().apply(fn)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        check_observation(observations, self.config.obs_dim, self.config.groups)
        fused, gates, shares, weights = self._front(observations.float())
        self.last_gates, self.last_shares, self.last_weights = (
            gates.detach(),
            shares.detach(),
            weights.detach(),
        )
        return fused


def _extractor_config(config: Any) -> PolicyConfig:
    """The extractor's :class:`PolicyConfig` from what ``features_extractor_kwargs`` gave: a
    config, its ``to_dict()`` form (a hyperparameter file's, which holds no Python objects) or
    a map of some of its fields over the ``cpu`` preset, a preset name, or None (the ``cpu``
    preset). Anything else is one error (it was an ``AttributeError`` of ``obs_dim``, and so
    were the dict and the name)."""
    if config is None:
        return policy_preset("cpu")
    if isinstance(config, PolicyConfig):
        return config
    if isinstance(config, str):
        return policy_preset(config)
    if isinstance(config, Mapping):
        # the fields left out are the default's, the cpu preset's (PolicyConfig's own
        # defaults, the paper's sizes, made {"variant": "constrained"} an extractor of 1.2
        # million weights where the left-out config gives one of 30 thousand)
        return PolicyConfig.from_dict({**policy_preset("cpu").to_dict(), **config})
    raise GatetraceError(
        "GroupGatedExtractor's config must be a PolicyConfig (policy_preset(name, groups=...)), "
        f"its to_dict() form or a preset name, got {type(config).__name__}"
    )


class Sb3Policy:
    """A Stable-Baselines3 model with a :class:`GroupGatedExtractor`, seen as a gatetrace
    policy, so that :func:`gatetrace.trace.env_rollout.rollout_env` records its priority traces.

    Works with on-policy models whose policy is SB3's ``ActorCriticPolicy`` (PPO, A2C) or
    sb3-contrib's ``RecurrentActorCriticPolicy`` (RecurrentPPO), on a MultiDiscrete action
    space with the same number of choices on every axis. Each call returns the action logits
    of every axis, the value, and the actor's extractor's gates, shares and applied weights;
    the recurrent state (for RecurrentPPO) is the actor's and the critic's LSTM states.

    Args:
        model: the SB3 model (e.g. ``PPO("MlpPolicy", env, policy_kwargs={
            "features_extractor_class": GroupGatedExtractor, ...})``).
    """

    def __init__(self, model) -> None:
        policy = getattr(model, "policy", None)
        if policy is None or not all(
            hasattr(policy, m) for m in ("get_distribution", "predict_values", "action_space")
        ):
            raise GatetraceError(
                "Sb3Policy takes an on-policy actor-critic SB3 model (PPO, A2C, RecurrentPPO), "
                f"got {type(model).__name__}"
            )
        vec_normalize = getattr(model, "get_vec_normalize_env", lambda: None)()
        if vec_normalize is not None and getattr(vec_normalize, "norm_obs", False):
            # (it said to "record them with a normalising env", which this refusal, made
            # whatever env is given, never let anyone do)
            raise GatetraceError(
                "the SB3 model was trained with VecNormalize observations; its traces would be "
                "recorded on observations it never saw, so Sb3Policy takes only a model trained "
                "on its env's own observations: normalise inside each sub-env instead (e.g. "
                "gymnasium.wrappers.NormalizeObservation; VecNormalize(norm_obs=False) may still "
                "normalise the rewards), so that the traces hold what the model saw"
            )
        self.model, self.policy = model, policy
        extractor = getattr(self.policy, "pi_features_extractor", None) or getattr(
            self.policy, "features_extractor", None
        )
        if not isinstance(extractor, GroupGatedExtractor):
            raise GatetraceError(
                "the SB3 model's features extractor is not a GroupGatedExtractor "
                f"(got {type(extractor).__name__}); it has no gates to record"
            )
        space = self.policy.action_space
        if not isinstance(space, gym.spaces.MultiDiscrete) or len(set(space.nvec.tolist())) != 1:
            # (the shared hint: it had its own words for a Box and a Discrete space, and
            # none for a MultiBinary or an uneven MultiDiscrete one)
            hint = action_space_hint(space, own_config=False, model_space=True)
            if isinstance(space, gym.spaces.Discrete) and int(space.start) and space.n >= 2:
                # (SB3 takes a Discrete start and ignores it, as a MultiDiscrete one: it sent
                # the env 0 … n−1, so the wrapper adds the start)
                hint += (
                    f"; SB3 ignored the start {int(space.start)}: this model sent the env "
                    f"0 … {int(space.n) - 1} in training"
                )
            raise GatetraceError(
                f"the SB3 model's action space must be MultiDiscrete with equal sizes, got "
                f"{space_text(space)}{hint}"
            )
        if space.start.any():
            # SB3 ignores a start: its model sent the env the indices 0 … n−1 in training, and
            # rollout_env, which adds the start, would fly other actions than the model's
            raise GatetraceError(
                f"the SB3 model's action space {space_text(space)} has a non-zero start, which "
                "Stable-Baselines3 does not support (it sends the env the indices 0 … n−1, and "
                "its env checker warns of it): so the model was trained on other actions than "
                "the env's; give the env a MultiDiscrete starting at 0 and shift the actions "
                "inside it"
            )
        import dataclasses

        self.extractor = extractor
        self.config = dataclasses.replace(
            extractor.config, action_nvec=tuple(int(c) for c in space.nvec)
        )
        self.recurrent = hasattr(self.policy, "lstm_hidden_state_shape")
        # the start its model was trained on, as a loaded run's policy carries it: 0 (SB3 sent
        # its env the indices), so rollout_env refuses an env of another start (it added that
        # start, and the traces flew other actions than the model's, without a word)
        self.action_start = (0,) * len(space.nvec)

    def trace_config(self) -> dict[str, object]:
        """What the trace metadata records of this model: the gated extractor's settings (not
        the gatetrace network's LSTM, stack or heads, which an SB3 model does not have) and the
        SB3 algorithm, policy class, layer sizes and LSTM."""
        front = (
            "groups", "variant", "embed_large", "embed_small", "large_group_min_size",
            "encoder_layers", "gate_hidden", "gate_eps", "fusion_width", "fusion_layers",
            "raw_width", "input_gain", "action_nvec",
        )  # fmt: skip
        import stable_baselines3

        p = self.policy
        sb3: dict[str, object] = {
            "algorithm": type(self.model).__name__,
            "policy": type(p).__name__,
            "net_arch": getattr(p, "net_arch", None),
            "share_features_extractor": getattr(p, "share_features_extractor", None),
            "version": stable_baselines3.__version__,
        }
        if self.recurrent:
            sb3["lstm_hidden_state_shape"] = list(p.lstm_hidden_state_shape)
            sb3["shared_lstm"] = bool(getattr(p, "shared_lstm", False))
            sb3["critic_lstm"] = getattr(p, "lstm_critic", None) is not None
        extractor = {k: v for k, v in self.config.to_dict().items() if k in front}
        return {"extractor": extractor, "sb3": sb3}

    def parameters(self):
        return self.policy.parameters()

    def eval(self) -> Sb3Policy:
        self.policy.set_training_mode(False)
        return self

    def initial_state(self, batch: int):
        """Zero LSTM states (RecurrentPPO) as ``((h, c) actor, (h, c) critic)``; else empty."""
        device = self.policy.device
        if not self.recurrent:
            return torch.zeros(0, device=device), torch.zeros(0, device=device)
        layers, _, hidden = self.policy.lstm_hidden_state_shape
        # (the LSTM's own dtype: torch's default one, float64 after set_default_dtype, was
        # refused by the LSTM of float32 weights)
        dtype = self.policy.lstm_actor.weight_hh_l0.dtype
        zero = torch.zeros(layers, batch, hidden, device=device, dtype=dtype)
        return (zero, zero.clone()), (zero.clone(), zero.clone())

    def __call__(self, obs: torch.Tensor, state, start: torch.Tensor | None = None):
        """One step: the extractors, LSTMs and heads run once each, as in the policy's own
        ``forward`` (which returns a sampled action, not the logits)."""
        from gatetrace.policy.outputs import PolicyOutput

        p = self.policy
        features = p.extract_features(obs)  # the actor's extractor first, then the critic's
        pi, vf = (features, features) if p.share_features_extractor else features
        gates, shares, weights = self._gates()
        if self.recurrent:
            starts = torch.zeros(obs.shape[0]) if start is None else start
            starts = starts.to(obs.device, torch.float32)
            pi, state_pi = p._process_sequence(pi, state[0], starts, p.lstm_actor)
            if p.lstm_critic is not None:
                vf, state_vf = p._process_sequence(vf, state[1], starts, p.lstm_critic)
            elif p.shared_lstm:
                vf, state_vf = pi, state_pi
            else:  # a feed-forward critic; its state slot carries the actor's, as in SB3
                vf, state_vf = p.critic(vf), state_pi
            state = (state_pi, state_vf)
        pi, vf = p.mlp_extractor.forward_actor(pi), p.mlp_extractor.forward_critic(vf)
        value = p.value_net(vf)
        dist = p._get_action_dist_from_latent(pi)
        logits = torch.stack([d.logits for d in dist.distribution], dim=1)
        return PolicyOutput(logits, value.reshape(-1), gates, shares, weights, state)

    def _gates(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        e = self.extractor
        return e.last_gates, e.last_shares, e.last_weights
