"""Configuration of recurrent PPO training: the algorithm (ML-Agents names, defaults) and the run.

:class:`PPOConfig` field names follow Unity ML-Agents' trainer YAML (``batch_size``,
``buffer_size``, ``beta``, ``epsilon``, ``lambd``, ``num_epoch``, ``time_horizon``,
``sequence_length``), with ML-Agents' defaults (SPEC §6). :class:`TrainConfig` holds what
belongs to one run: length, seed, logging and checkpoint periods.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from gatetrace._device import check_device_name
from gatetrace._fields import check_fields
from gatetrace.errors import GatetraceError
from gatetrace.policy.config import PolicyConfig, as_plain_numbers

__all__ = ["PPO_PRESETS", "PPOConfig", "RunConfig", "Schedule", "TrainConfig", "ppo_preset"]

Schedule = Literal["linear", "constant"]
Precision = Literal["float32", "bfloat16"]


def _check_range(owner: str, name: str, value: float, lo: float, hi: float) -> None:
    if not (lo <= value <= hi):
        raise GatetraceError(f"{owner} {name} must lie in [{lo:g}, {hi:g}], got {value!r}")


def _check_int(owner: str, name: str, value: int, lo: int, hi: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
        raise GatetraceError(f"{owner} {name} must be an integer in [{lo}, {hi}], got {value!r}")


@dataclass(frozen=True)
class PPOConfig:
    """Recurrent PPO hyperparameters (ML-Agents defaults unless noted)."""

    batch_size: int = 1024
    """Samples per gradient step (a whole number of sequences)."""
    buffer_size: int = 10240
    """Samples per update = num_envs × time_horizon."""
    learning_rate: float = 3e-4
    """Initial Adam step size."""
    learning_rate_schedule: Schedule = "linear"
    """``linear``: decays to 1e-10 at total_steps (ML-Agents); ``constant``."""
    beta: float = 5e-3
    """Entropy bonus coefficient."""
    beta_schedule: Schedule = "linear"
    """``linear``: decays to 1e-5 at total_steps; ``constant``. A setting of its own (in
    ML-Agents it follows the learning rate's schedule unless given)."""
    epsilon: float = 0.2
    """Clip range ε of the surrogate and of the value estimate."""
    epsilon_schedule: Schedule = "linear"
    """``linear``: decays to 0.1 at total_steps; ``constant``. A setting of its own (in
    ML-Agents it follows the learning rate's schedule unless given)."""
    lambd: float = 0.95
    """GAE λ."""
    gamma: float = 0.99
    """Discount factor γ."""
    num_epoch: int = 3
    """Passes over the buffer per update."""
    time_horizon: int = 64
    """Steps collected per environment per update (the rollout length, bootstrapped at its end)."""
    sequence_length: int = 64
    """Length of the BPTT sequences (ML-Agents ``memory.sequence_length``); divides time_horizon."""
    value_coef: float = 0.5
    """Weight of the value loss in the total loss (ML-Agents: 0.5)."""
    value_clip: bool = True
    """Clip the value estimate around the rollout value (ML-Agents does)."""
    max_grad_norm: float | None = None
    """Global gradient-norm clip; None: no clip (ML-Agents clips no gradient; the cpu preset
    clips at 0.5)."""
    normalize_advantages: bool = True
    """Standardise advantages over the whole buffer before the epochs (ML-Agents does)."""
    critic_warmup_steps: int = 0
    """For the first this many env steps, updates train on the value loss (and the cloning term,
    if any) only: the policy-gradient and entropy terms are left out, so that a policy started
    from demonstrations is not pushed around by the advantages of a critic that has not yet seen
    its own returns. 0: off (ML-Agents has no such phase)."""

    def __post_init__(self) -> None:
        o = "ppo"
        # the types first, as from_dict checks them: value_clip="false" was true, and a string
        # number a TypeError from a comparison below
        check_fields(PPOConfig, dataclasses.asdict(self), o)
        as_plain_numbers(self)
        _check_int(o, "batch_size", self.batch_size, 1, 1 << 24)
        _check_int(o, "buffer_size", self.buffer_size, 1, 1 << 26)
        _check_int(o, "num_epoch", self.num_epoch, 1, 1000)
        _check_int(o, "time_horizon", self.time_horizon, 1, 1 << 16)
        _check_int(o, "sequence_length", self.sequence_length, 1, 1 << 16)
        if self.sequence_length > self.time_horizon:
            # (it read "an integer in [1, 64]", the 64 unnamed: the time_horizon)
            raise GatetraceError(
                f"ppo sequence_length ({self.sequence_length}) must be at most time_horizon "
                f"({self.time_horizon}) and divide it: a sequence is cut from one env's rollout"
            )
        _check_int(o, "critic_warmup_steps", self.critic_warmup_steps, 0, 1 << 40)
        _check_range(o, "learning_rate", self.learning_rate, 1e-12, 1.0)
        _check_range(o, "beta", self.beta, 0.0, 1.0)
        _check_range(o, "epsilon", self.epsilon, 1e-6, 1.0)
        _check_range(o, "lambd", self.lambd, 0.0, 1.0)
        _check_range(o, "gamma", self.gamma, 0.0, 1.0)
        _check_range(o, "value_coef", self.value_coef, 0.0, 1e3)
        if self.max_grad_norm is not None and not 1e-6 <= self.max_grad_norm <= 1e6:
            # (0 or inf is how one might ask for no clip: say how)
            raise GatetraceError(
                f"{o} max_grad_norm must lie in [1e-06, 1e+06], or be null for no clip, got "
                f"{self.max_grad_norm!r}"
            )
        for name in ("learning_rate_schedule", "beta_schedule", "epsilon_schedule"):
            if getattr(self, name) not in ("linear", "constant"):
                raise GatetraceError(
                    f"ppo {name} must be 'linear' or 'constant', got {getattr(self, name)!r}"
                )
        if self.time_horizon % self.sequence_length:
            raise GatetraceError(
                f"ppo sequence_length ({self.sequence_length}) must divide time_horizon "
                f"({self.time_horizon})"
            )
        if self.buffer_size % self.time_horizon:
            raise GatetraceError(
                f"ppo buffer_size ({self.buffer_size}) must be a multiple of time_horizon "
                f"({self.time_horizon}); it is num_envs × time_horizon"
            )
        if self.batch_size % self.sequence_length or self.buffer_size % self.batch_size:
            raise GatetraceError(
                f"ppo batch_size ({self.batch_size}) must be a multiple of sequence_length "
                f"({self.sequence_length}) and divide buffer_size ({self.buffer_size})"
            )

    @property
    def num_envs(self) -> int:
        """Environments stepped together: buffer_size / time_horizon."""
        return self.buffer_size // self.time_horizon

    def replace(self, **changes: Any) -> PPOConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PPOConfig:
        return cls(**check_fields(cls, data, "ppo"))


#: ``paper``: ML-Agents defaults (SPEC §6), 160 environments × 64 steps.
#: ``cpu``: 64 environments × 64 steps, shorter BPTT sequences, smaller minibatches, a larger step
#: size, a smaller entropy bonus, no value clipping (the urban returns are ~100, far beyond
#: ε = 0.2, so a clipped critic would learn very slowly) and a gradient-norm clip of 0.5
#: (common PPO practice; the shipped pretrained policies were trained with it).
PPO_PRESETS: dict[str, PPOConfig] = {
    "paper": PPOConfig(),
    "cpu": PPOConfig(
        buffer_size=4096,
        batch_size=512,
        learning_rate=1e-3,
        beta=2e-3,
        sequence_length=16,
        value_clip=False,
        max_grad_norm=0.5,
    ),
}


def ppo_preset(name: str) -> PPOConfig:
    """The PPO settings of the preset ``name`` (:data:`PPO_PRESETS`: ``paper`` or ``cpu``,
    docs/training.md); another name is one error listing them."""
    if not isinstance(name, str) or name not in PPO_PRESETS:  # (a list: unhashable, TypeError)
        raise GatetraceError(f"ppo preset must be one of {', '.join(PPO_PRESETS)}, got {name!r}")
    return PPO_PRESETS[name]


@dataclass(frozen=True)
class TrainConfig:
    """One training run: its length, seed, logging and checkpointing."""

    total_steps: int = 2_000_000
    """Environment steps (summed over all environments) to train for (ML-Agents ``max_steps``)."""
    seed: int = 0
    """Seed of network initialisation, action sampling, minibatch order and env resets."""
    summary_freq: int = 50_000
    """Environment steps between metric rows (rounded up to whole updates)."""
    checkpoint_interval: int = 500_000
    """Environment steps between checkpoints (rounded up to whole updates)."""
    keep_checkpoints: int = 5
    """Most recent checkpoints kept on disk."""
    rolling_window: int = 100
    """Episodes in the rolling success rate."""
    success_threshold: float = 0.95
    """Success rate that counts as converged (paper: cumulative rate above 95 %)."""
    stop_at_rolling: float | None = None
    """Stop early once the success rate of the last ``rolling_window`` episodes reaches this
    value, once that many have ended (with ``curriculum``, of the episodes begun at reach 1;
    ``None``: never)."""
    threads: int = 1
    """torch intra-op threads."""
    device: str = "cpu"
    """Where the network trains: ``cpu``, ``cuda``, ``cuda:N``, or ``auto`` (CUDA if present).
    The env always steps on the CPU; only its observations and actions cross over."""
    precision: Precision = "float32"
    """``float32``, or ``bfloat16``: the network's matrix products run in bfloat16 (CPU autocast,
    float32 weights, optimizer and losses), much faster on CPUs with AMX or AVX-512 BF16."""
    curriculum: bool = False
    """Start curriculum (envs with ``set_start_reach``, e.g. the urban drone): episodes start on
    the route within ``curriculum_start`` × its length of the target, and the reach grows by
    ``curriculum_step`` whenever the last ``rolling_window`` episodes begun at the current reach
    succeeded at ``curriculum_threshold`` or more, up to 1 (the task's own start); the early stop
    and the convergence counts only look at the episodes begun at reach 1."""
    curriculum_start: float = 0.1
    """First reach of the start curriculum, in (0, 1]."""
    curriculum_step: float = 0.1
    """Reach added at each level-up of the start curriculum, in (0, 1]."""
    curriculum_threshold: float = 0.8
    """Rolling success rate that moves the start curriculum on, in [0, 1]."""
    demos: str | None = None
    """Behavioural cloning from demonstrations (like ML-Agents' ``behavioral_cloning``):
    ``scripted`` (the urban drone's scripted pilot, recorded into RUN_DIR/demos.npz when the run
    starts) or an ``.npz`` file from ``gatetrace record-demos`` (copied there); None: off."""
    demo_episodes: int = 100
    """Episodes of the scripted pilot recorded for ``demos='scripted'``."""
    demo_preference_aware: bool = False
    """For ``demos='scripted'``: the pilot plans each episode's route for its preference
    (ω0, ω1), trading time for radio coverage as the reward weighs them (False: the shortest
    route whatever the preference; docs/training.md, "Preference-aware demonstrations")."""
    bc_strength: float = 0.5
    """Weight of the cloning loss (mean −log π(a_demo | o_demo)) in each PPO minibatch's loss."""
    bc_steps: int = 0
    """Env steps over which the cloning weight decays linearly to 0 (0: it stays constant)."""
    bc_pretrain_steps: int = 0
    """Gradient steps of cloning alone (batches of ppo batch_size samples, at the initial learning
    rate) before the first rollout; a checkpoint follows them."""
    bc_pretrain_decay: bool = False
    """The learning rate of the cloning-only steps decays from ``bc_pretrain_lr`` to zero along a
    cosine (False: it stays at ``bc_pretrain_lr``)."""
    bc_pretrain_lr: float | None = None
    """Learning rate of the cloning pretraining (its cloning and its value steps); None: the
    PPO learning rate. A fast clone needs a higher rate than the PPO updates that follow it can
    stand: at the clone's rate they blur a sharpened clone within a few updates."""
    bc_sharpen: float = 1.0
    """After the cloning pretraining, the action logits are multiplied by this factor (the
    policy head's last layer is scaled; 1: unchanged). Every state keeps its most likely action;
    the sampled actions, which fly the training episodes, follow it more often (a clone keeps
    the uncertainty of labels it cannot tell apart)."""
    bc_relabel: bool = False
    """After the cloning pretraining (and ``bc_sharpen``), the demonstrations' actions become
    the pretrained policy's most likely actions on them, so that the cloning term of the PPO
    updates holds the policy to what it learned instead of pulling it back, where it and the
    demonstrator differ, toward the uncertainty that ``bc_sharpen`` took out."""
    eval_episodes: int = 0
    """Greedy evaluation at every metrics row: this many episodes (the same seeds each time),
    flown in a separate env with the most likely action on each axis; 0: off."""
    stop_at_eval: float | None = None
    """Stop early once a greedy evaluation's success rate reaches this (``None``: never)."""
    export_onnx: bool = True
    """Write RUN_DIR/model.onnx at the end."""

    def __post_init__(self) -> None:
        o = "train"
        check_fields(TrainConfig, dataclasses.asdict(self), o)  # the types first, as in PPOConfig
        as_plain_numbers(self)
        _check_int(o, "total_steps", self.total_steps, 1, 1 << 40)
        _check_int(o, "seed", self.seed, 0, 2**32 - 1)
        _check_int(o, "summary_freq", self.summary_freq, 1, 1 << 40)
        _check_int(o, "checkpoint_interval", self.checkpoint_interval, 1, 1 << 40)
        _check_int(o, "keep_checkpoints", self.keep_checkpoints, 1, 1000)
        _check_int(o, "rolling_window", self.rolling_window, 1, 1_000_000)
        _check_int(o, "threads", self.threads, 1, 1024)
        _check_range(o, "success_threshold", self.success_threshold, 0.0, 1.0)
        for name in ("curriculum_start", "curriculum_step"):  # (a reach of 0 starts on the
            value = getattr(self, name)  # target, a step of 0 never moves on)
            if not 0.0 < value <= 1.0:
                raise GatetraceError(f"{o} {name} must lie in (0, 1], got {value!r}")
        _check_range(o, "curriculum_threshold", self.curriculum_threshold, 0.0, 1.0)
        check_device_name("train", self.device)
        if self.precision not in ("float32", "bfloat16"):
            raise GatetraceError(
                f"train precision must be 'float32' or 'bfloat16', got {self.precision!r}"
            )
        if self.stop_at_rolling is not None:
            _check_range(o, "stop_at_rolling", self.stop_at_rolling, 0.0, 1.0)
        if self.demos is not None and (not isinstance(self.demos, str) or not self.demos):
            raise GatetraceError(
                f"train demos must be 'scripted', a demonstration file or null, got {self.demos!r}"
            )
        _check_int(o, "demo_episodes", self.demo_episodes, 1, 100_000)
        _check_int(o, "eval_episodes", self.eval_episodes, 0, 100_000)
        if self.stop_at_eval is not None:
            _check_range(o, "stop_at_eval", self.stop_at_eval, 0.0, 1.0)
            if self.eval_episodes == 0:
                raise GatetraceError("train stop_at_eval needs eval_episodes > 0")
        _check_range(o, "bc_strength", self.bc_strength, 0.0, 100.0)
        _check_int(o, "bc_steps", self.bc_steps, 0, 1 << 40)
        _check_int(o, "bc_pretrain_steps", self.bc_pretrain_steps, 0, 10_000_000)
        _check_range(o, "bc_sharpen", self.bc_sharpen, 0.01, 100.0)
        if self.bc_pretrain_lr is not None:
            _check_range(o, "bc_pretrain_lr", self.bc_pretrain_lr, 1e-12, 1.0)
        if not isinstance(self.bc_pretrain_decay, bool):
            raise GatetraceError(
                f"train bc_pretrain_decay must be true or false, got {self.bc_pretrain_decay!r}"
            )
        if not isinstance(self.demo_preference_aware, bool):
            raise GatetraceError(
                "train demo_preference_aware must be true or false, got "
                f"{self.demo_preference_aware!r}"
            )
        if self.demo_preference_aware and self.demos != "scripted":
            raise GatetraceError(
                "train demo_preference_aware plans the scripted pilot's routes; it needs demos "
                f"'scripted', got {self.demos!r}"
            )
        if not isinstance(self.bc_relabel, bool):
            raise GatetraceError(f"train bc_relabel must be true or false, got {self.bc_relabel!r}")
        if (
            self.bc_sharpen != 1.0
            or self.bc_relabel
            or self.bc_pretrain_decay
            or self.bc_pretrain_lr is not None
        ) and self.bc_pretrain_steps == 0:
            raise GatetraceError(
                "train bc_sharpen, bc_relabel, bc_pretrain_decay and bc_pretrain_lr need "
                "bc_pretrain_steps > 0"
            )
        if self.demos is None and (self.bc_pretrain_steps > 0 or self.bc_steps > 0):
            # (the trainer clones nothing without demonstrations: they were ignored)
            raise GatetraceError(
                "train bc_pretrain_steps and bc_steps need demos ('scripted' or a "
                "demonstration file)"
            )

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        return cls(**check_fields(cls, data, "train"))


@dataclass(frozen=True)
class RunConfig:
    """Everything a run needs: policy shape, PPO settings, run settings and the env's keywords."""

    policy: PolicyConfig
    """The network (variant, widths, grouping)."""
    ppo: PPOConfig
    """The algorithm."""
    train: TrainConfig
    """Length, seed, logging."""
    env: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Keywords that rebuild the vector env (for ``--resume``; the trainer does not read them)."""
    preset: str = "custom"
    """Name of the preset the run was built from."""
    recipe: str | None = None
    """Name of the recipe (``gatetrace train --recipe``) whose options the run started from, or
    None: provenance only (the options themselves are in the other sections)."""

    def __post_init__(self) -> None:
        # each section a config object, or its to_dict() form read by that class's from_dict
        # (a dict was an AttributeError inside the trainer, after the env was made)
        sections = (
            ("policy", PolicyConfig, "policy_preset(name, groups=...)"),
            ("ppo", PPOConfig, "ppo_preset(name)"),
            ("train", TrainConfig, "TrainConfig(total_steps=..., seed=...)"),
        )
        for name, cls, how in sections:
            value = getattr(self, name)
            if isinstance(value, Mapping):
                object.__setattr__(self, name, cls.from_dict(dict(value)))
            elif not isinstance(value, cls):
                raise GatetraceError(
                    f"RunConfig {name} must be a {cls.__name__} ({how}) or its to_dict() form, "
                    f"got {type(value).__name__}"
                )
        if not isinstance(self.env, Mapping):
            raise GatetraceError(
                f"RunConfig env must be a map of the env's keywords, got {type(self.env).__name__}"
            )
        object.__setattr__(self, "env", dict(self.env))
        if not isinstance(self.preset, str):
            raise GatetraceError(f"RunConfig preset must be a name, got {self.preset!r}")
        if self.recipe is not None and not isinstance(self.recipe, str):
            raise GatetraceError(f"RunConfig recipe must be a name or None, got {self.recipe!r}")
        warmup, total = self.ppo.critic_warmup_steps, self.train.total_steps
        if warmup >= total:  # (every update trained the value alone, without a word)
            raise GatetraceError(
                f"ppo critic_warmup_steps ({warmup}) must be below train total_steps ({total}): "
                "the policy would never be trained"
            )

    def to_dict(self) -> dict[str, Any]:
        return {
            "policy": self.policy.to_dict(),
            "ppo": self.ppo.to_dict(),
            "train": self.train.to_dict(),
            "env": dict(self.env),
            "preset": self.preset,
            "recipe": self.recipe,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunConfig:
        if not isinstance(data, dict):
            raise GatetraceError(f"a run config must be a JSON object, got {type(data).__name__}")
        for key in ("policy", "ppo", "train"):
            if key not in data:
                raise GatetraceError(f"run config lacks its {key!r} section")
        if not isinstance(data.get("env", {}), dict):
            raise GatetraceError(f"run config env must be a JSON object, got {data['env']!r}")
        recipe = data.get("recipe")  # (absent from runs of versions that did not record it)
        if recipe is not None and not isinstance(recipe, str):
            raise GatetraceError(f"run config recipe must be a name or null, got {recipe!r}")
        return cls(
            policy=PolicyConfig.from_dict(data["policy"]),
            ppo=PPOConfig.from_dict(data["ppo"]),
            train=TrainConfig.from_dict(data["train"]),
            env=dict(data.get("env", {})),
            preset=str(data.get("preset", "custom")),
            recipe=recipe,
        )
