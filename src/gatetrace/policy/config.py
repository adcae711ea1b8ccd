"""Configuration of the group-gated recurrent policy, with the named presets ``paper`` and ``cpu``.

Every width and depth of the network of paper §3.2 (eq. 1–23) is a field here; the ``paper``
preset holds exactly the paper's numbers (SPEC §5), the ``cpu`` preset a small network that
trains fast on two CPU cores. The observation grouping is data
(:class:`~gatetrace.groups.GroupSpec`),so the same network serves any flat Box observation.
"""

from __future__ import annotations

import dataclasses
import itertools
import numbers
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from gatetrace._fields import check_fields, json_object
from gatetrace.errors import GatetraceError, counted, noun
from gatetrace.groups import URBAN_DRONE_GROUPS, GroupSpec

__all__ = ["GATE_VARIANTS", "PRESETS", "GateVariant", "PolicyConfig", "policy_preset"]

#: The most action axes, and choices per axis, a policy may have: what a trace file holds
#: (:mod:`gatetrace.trace.schema` reads no more, so that a damaged file cannot ask for millions
#: of columns).
MAX_ACTION_AXES = 64
MAX_ACTION_CHOICES = 1024

GateVariant = Literal["unconstrained", "constrained", "ungated"]
#: The three variants of the paper: sigmoid gates (main method), sum-to-one gates, no gate.
GATE_VARIANTS: tuple[str, ...] = ("unconstrained", "constrained", "ungated")


def discrete_wrapper(n: int, start: int = 0) -> str:
    """The one-line wrap that makes a ``Discrete(n, start)`` action space the one-axis
    ``MultiDiscrete([n])`` the policy takes (for the errors that refuse a Discrete space)."""
    # (the env's first action; a negative one read "int(a[0]) + -1")
    first = f" + {start}" if start > 0 else f" - {-start}" if start < 0 else ""
    return (
        f"gymnasium.wrappers.TransformAction(env, lambda a: int(a[0]){first}, "
        f"gymnasium.spaces.MultiDiscrete([{n}]))"
    )


def box_wrapper(space: Any) -> str:
    """How to discretise a continuous ``Box`` action space into the ``MultiDiscrete`` one the
    policy takes (for the errors that refuse a Box action space; before, they named no way)."""
    d = int(np.prod(space.shape)) if space.shape else 1
    a = "a" if len(space.shape) == 1 else "a.reshape(low.shape)"  # (a Box of other axes)
    bounds = (
        "= env.action_space.low, env.action_space.high"
        if np.isfinite(space.low).all() and np.isfinite(space.high).all()
        else "the ends of the range each axis is to cover (the space's bounds are not all finite)"
    )
    return (
        "a Box action is continuous, and gatetrace's policies and traces take one of n choices "
        "per axis: "
        "discretise it, wrapping each sub-env as gymnasium.wrappers.TransformAction(env, "
        f"lambda a: low + {a} * (high - low) / (n - 1), "
        f"gymnasium.spaces.MultiDiscrete([n] * {d})) with low, high {bounds} and n ≥ 2 "
        "choices per axis"
    )


def action_space_hint(space: Any, *, own_config: bool = True, model_space: bool = False) -> str:
    """What to change for an action space that is not the policy's MultiDiscrete (appended to
    the refusal): a Discrete one wrapped as one axis, a MultiBinary one as axes of 2 choices,
    another MultiDiscrete by ``action_nvec``
    (or, where no action_nvec can take it, the axes of one choice left out, unequal ones made
    equal). ``own_config`` False: the policy's sizes are not a ``PolicyConfig``'s to set (a
    Stable-Baselines3 model's, which it took from the wrapped env it was trained on).
    ``model_space`` True (with ``own_config`` False): ``space`` is the Stable-Baselines3 model's
    own, the one it was trained on, so the wrap is one to make before training a model."""
    import gymnasium as gym

    def then(own: str, sep: str = "") -> str:
        """What follows the wrap: ``own`` for a gatetrace policy, else where the wrap goes."""
        if own_config:
            return own
        return f"{sep} before training" if model_space else ", as the env the model was trained on"

    if isinstance(space, gym.spaces.Discrete):
        n = int(space.n)
        if n < 2:  # (it said to set action_nvec=(1,), which PolicyConfig refuses)
            return (
                f"; a Discrete({n}) action is no choice (the policy's action_nvec takes at least "
                "2 choices per axis): give the env's action space at least 2"
            )
        return (
            f"; a Discrete({n}) action is one axis of {n} choices: wrap each sub-env as "
            f"{discrete_wrapper(n, int(space.start))}"
            + then(f" and set PolicyConfig action_nvec=({n},)")
        )
    if isinstance(space, gym.spaces.MultiBinary) and len(space.shape) == 1:
        n = int(space.shape[0])
        # (refused without a word of what to do, while it is n axes of 2 choices)
        return (
            f"; a MultiBinary({n}) action is {n} {'axis' if n == 1 else 'axes'} of 2 choices: "
            "wrap each sub-env as gymnasium.wrappers.TransformAction(env, lambda a: "
            f"a.astype('int8'), gymnasium.spaces.MultiDiscrete([2] * {n}))"
            + then(f" and set PolicyConfig action_nvec=(2,) * {n}")
        )
    if isinstance(space, gym.spaces.MultiDiscrete) and space.nvec.ndim == 1:
        nvec = tuple(int(c) for c in space.nvec)
        # the model's own sizes are to be changed before training one
        before = ", before training" if model_space and not own_config else ""
        # (before, it said to set action_nvec to these sizes, which PolicyConfig refuses)
        if min(nvec) < 2:
            return (
                "; an axis of one choice is none (the policy's action_nvec takes at least 2 "
                f"choices per axis): leave the axes of size 1 out of the env's action space{before}"
            )
        if len(set(nvec)) != 1:
            return (
                "; the policy takes the same number of choices on every axis (action_nvec of "
                f"equal sizes): give each of the {len(nvec)} axes {max(nvec)} choices, the env "
                f"mapping the extra choices of the smaller axes onto its own{before}"
            )
        return f"; set the policy's action_nvec to {nvec} (PolicyConfig.replace(action_nvec=...))"
    if isinstance(space, gym.spaces.Box):  # (refused without a word of what to do)
        d = int(np.prod(space.shape)) if space.shape else 1
        return f"; {box_wrapper(space)}" + then(
            f", and set PolicyConfig action_nvec=(n,) * {d}", ","
        )
    return ""


def flatten_hint(space: Any) -> str:
    """How to flatten an observation space that is not a flat Box, for the errors that refuse
    one: gymnasium's ``FlattenObservation``, and for a ``Dict`` space the flat entries of each
    key, which Gymnasium lays out in the order of its sorted keys, not the order the env wrote
    them in (a grouping in that order named every gate after another key's entries)."""
    import gymnasium as gym

    text = "flatten it, e.g. gymnasium.wrappers.FlattenObservation"
    if isinstance(space, gym.spaces.Discrete | gym.spaces.MultiDiscrete):
        # (its flat form is one-hot, more entries than its values: a grouping of as many
        # entries as values, as the refusal's "flat Box of N entries" read, was refused again)
        nvec = [int(space.n)] if isinstance(space, gym.spaces.Discrete) else space.nvec.ravel()
        bounds = np.cumsum([0, *(int(c) for c in nvec)])
        axes = ", ".join(f"[{a}, {b}]" for a, b in itertools.pairwise(bounds))
        values = "its value" if len(nvec) == 1 else f"its {len(nvec)} values"
        return (
            f"{text}, which one-hot encodes it into {bounds[-1]} entries ({axes}, one range "
            f"per value; or, to keep {values} as numbers, wrap it in "
            "gymnasium.wrappers.TransformObservation to a Box)"
        )
    if not isinstance(space, gym.spaces.Dict) or not space.spaces:
        return text
    layout, start = [], 0
    for key, sub in space.spaces.items():
        try:
            size = int(gym.spaces.flatdim(sub))
        except (ValueError, NotImplementedError, TypeError):  # (a Sequence or Graph space)
            return text
        layout.append(f"{key!r}: [{start}, {start + size}]")
        start += size
    return (
        f"{text}, which lays the keys out in the space's order, {{{', '.join(layout)}}}: "
        "group the flat entries so (GroupSpec.from_dict)"
    )


def space_text(space: Any) -> str:
    """A Gymnasium space as the one line of a message: its text with NumPy's line breaks joined
    (a Box of bounds per entry, or a MultiDiscrete of two dimensions, spanned lines), or past
    160 characters its type, shape and dtype (or number of spaces)."""
    text = " ".join(str(space).split())
    if len(text) <= 160:
        return text
    shape, dtype = getattr(space, "shape", None), getattr(space, "dtype", None)
    if shape is not None:
        return f"{type(space).__name__} of shape {tuple(shape)}" + (f", {dtype}" if dtype else "")
    size = len(space) if hasattr(space, "__len__") else None
    return f"{type(space).__name__} of {size} spaces" if size is not None else text[:157] + "..."


def as_plain_numbers(config: Any) -> None:
    """Put Python ints and floats in place of the NumPy scalars in the fields of the frozen
    dataclass ``config`` (and in its number maps), after check_fields has taken them as
    numbers: the range checks take them then, and ``to_dict`` gives JSON numbers (json wrote
    a NumPy float32 as a string, which a resume then refused)."""

    def plain(v: Any) -> Any:
        if isinstance(v, bool | int | float) or not isinstance(v, numbers.Real):
            return v
        return int(v) if isinstance(v, numbers.Integral) else float(v)

    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        if isinstance(v, dict):
            new = {k: plain(x) for k, x in v.items()}
            if any(new[k] is not v[k] for k in v):
                object.__setattr__(config, f.name, new)
        elif plain(v) is not v:
            object.__setattr__(config, f.name, plain(v))


@dataclass(frozen=True)
class PolicyConfig:
    """Shape of the group-gated recurrent actor-critic (paper Fig. 2, eq. 1–23)."""

    groups: GroupSpec = URBAN_DRONE_GROUPS
    """Partition of the observation into named groups; one encoder and one gate per group."""
    variant: GateVariant = "unconstrained"
    """``unconstrained`` β = g (eq. 9), ``constrained`` β = g/(Σg+ε) (eq. 10), ``ungated`` β = 1."""
    embed_large: int = 128
    """Embedding width m_k of groups with at least ``large_group_min_size`` entries (eq. 3)."""
    embed_small: int = 64
    """Embedding width m_k of the smaller groups."""
    large_group_min_size: int = 3
    """Groups of this many entries or more get ``embed_large`` units (the paper's 3-D groups)."""
    encoder_layers: int = 1
    """Linear+ReLU layers in each group encoder f_φk (all of width m_k)."""
    gate_hidden: int = 64
    """Hidden width of the gating MLP on [Z; o] (eq. 7)."""
    gate_eps: float = 1e-6
    """ε of the shares p = g/(Σg+ε) (eq. 10, 14)."""
    fusion_width: int = 512
    """Width of the two layers on the gated embeddings Z (eq. 15–16) and of the fusion (eq. 19)."""
    fusion_layers: int = 2
    """Number of layers on the gated embeddings before fusion (eq. 15–16: 2)."""
    raw_width: int = 512
    """Width of the raw-observation branch r_t (eq. 17)."""
    trunk_width: int = 512
    """Width of the deep fully connected stack (eq. 20)."""
    trunk_depth: int = 8
    """Number of layers N of the deep stack (eq. 20: 8)."""
    lstm_hidden: int = 512
    """Hidden size of the LSTM (eq. 22)."""
    lstm_layers: int = 1
    """Number of stacked LSTM layers."""
    head_hidden: tuple[int, ...] = ()
    """Hidden widths of the separate policy and value MLP heads (eq. 23); empty = linear heads."""
    action_nvec: tuple[int, ...] = (3, 3, 3)
    """MultiDiscrete action sizes; one categorical head per axis (all axes the same size)."""
    input_gain: dict[str, float] = field(default_factory=dict)
    """Fixed gain per observation group (by name), applied to the observation before the
    network (default: none). For observations whose useful range is a small part of their scale,
    e.g. the goal vector near the target (10 m is 0.011 of the built-in city's size)."""
    detach_critic: bool = False
    """The value loss trains the value head only: the head reads the LSTM output detached, so
    the shared layers learn from the policy loss (and cloning) alone. The forward values are
    the same. Off by default (the paper's network trains the shared layers on both losses)."""
    extra: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)
    """Free-form notes stored with the model (not used by the network)."""

    def __post_init__(self) -> None:
        # the types first, as from_dict checks them (a string gate_eps was a TypeError from a
        # comparison, a groups map an AttributeError, 2.5 choices or a gain of '2' accepted);
        # the JSON forms are taken: a {name: [start, stop]} grouping, lists for the tuples
        if not isinstance(self.groups, GroupSpec | Mapping):  # (said "an object (GroupSpec)")
            raise GatetraceError(
                "policy groups must be a GroupSpec (GroupSpec.from_sizes(names, sizes)) or its "
                f"{{name: [start, stop]}} map, got {self.groups!r}"
            )
        check_fields(PolicyConfig, {f.name: getattr(self, f.name) for f in _FIELDS}, "policy")
        as_plain_numbers(self)
        if not isinstance(self.groups, GroupSpec):
            try:
                groups = GroupSpec.from_dict(self.groups)  # lays groups out by start index
            except (AttributeError, TypeError, ValueError, IndexError) as exc:
                raise GatetraceError(
                    f"policy groups must be a {{name: [start, stop]}} object ({exc})"
                ) from None
            object.__setattr__(self, "groups", groups)
        for name in ("head_hidden", "action_nvec"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
        # (stored with the model as JSON: a set was written as its text, NaN as NaN)
        object.__setattr__(self, "extra", json_object(self.extra, "policy extra"))
        if self.variant not in GATE_VARIANTS:
            raise GatetraceError(
                f"policy variant must be one of {', '.join(GATE_VARIANTS)}, got {self.variant!r}"
            )
        for name in (
            "embed_large",
            "embed_small",
            "large_group_min_size",
            "encoder_layers",
            "gate_hidden",
            "fusion_width",
            "fusion_layers",
            "raw_width",
            "trunk_width",
            "lstm_hidden",
            "lstm_layers",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or not 1 <= value <= 65536:
                raise GatetraceError(
                    f"policy {name} must be an integer in [1, 65536], got {value!r}"
                )
        if not isinstance(self.trunk_depth, int) or not 0 <= self.trunk_depth <= 256:
            raise GatetraceError(
                f"policy trunk_depth must be an integer in [0, 256], got {self.trunk_depth!r}"
            )
        # the same ranges as the other widths and the stack's depth (a width of 10⁷ was taken,
        # and building the network tried to allocate tens of GB)
        if len(self.head_hidden) > 256:
            raise GatetraceError(
                f"policy head_hidden must hold at most 256 widths, got {len(self.head_hidden)}"
            )
        if any((not isinstance(w, int)) or not 1 <= w <= 65536 for w in self.head_hidden):
            raise GatetraceError(
                f"policy head_hidden must hold integers in [1, 65536], got {list(self.head_hidden)}"
            )
        if not isinstance(self.detach_critic, bool):
            raise GatetraceError(
                f"policy detach_critic must be true or false, got {self.detach_critic!r}"
            )
        unknown = sorted(set(self.input_gain) - set(self.groups.names))
        if unknown:
            raise GatetraceError(
                f"policy input_gain names unknown {noun(len(unknown), 'group')}: "
                + ", ".join(unknown)
            )
        if any(not (0.0 < float(v) <= 1e6) for v in self.input_gain.values()):
            raise GatetraceError(
                f"policy input_gain values must lie in (0, 1e6], got {self.input_gain}"
            )
        if not 0.0 < self.gate_eps <= 1e-2:
            raise GatetraceError(f"policy gate_eps must lie in (0, 0.01], got {self.gate_eps}")
        if not self.action_nvec or len(set(self.action_nvec)) != 1 or self.action_nvec[0] < 2:
            raise GatetraceError(
                "policy action_nvec must be a non-empty list of equal sizes of at least 2, "
                f"got {self.action_nvec}"
            )
        axes, choices = len(self.action_nvec), self.action_nvec[0]
        if axes > MAX_ACTION_AXES or choices > MAX_ACTION_CHOICES:
            # (such a policy trained and flew, and then its traces could not be written)
            raise GatetraceError(
                f"policy action_nvec of {counted(axes, 'axis', 'axes')} of {choices:,} choices: "
                "a trace file holds "
                f"at most {MAX_ACTION_AXES} axes of at most {MAX_ACTION_CHOICES} choices (a "
                "probability column for each), so the policy's traces could not be written"
            )

    @property
    def embed_dims(self) -> tuple[int, ...]:
        """m_k for each group k (paper: 128, 128, 128, 128, 64, 64, 64; Σ = 704)."""
        return tuple(
            self.embed_large if g.size >= self.large_group_min_size else self.embed_small
            for g in self.groups
        )

    @property
    def obs_dim(self) -> int:
        return self.groups.obs_dim

    @property
    def num_weights(self) -> int:
        """Numbers the network holds in its parameters and its group encoders' block masks,
        from its shape, without building it (:class:`~gatetrace.policy.GroupGatedPolicy`'s; a
        test keeps the two equal): what a run checks against the memory before it starts."""

        def mlp(sizes: list[int]) -> int:  # Linear layers between consecutive widths
            return sum(a * b + b for a, b in itertools.pairwise(sizes))

        d, k, m = self.obs_dim, self.num_groups, sum(self.embed_dims)
        f, r, h = self.fusion_width, self.raw_width, self.lstm_hidden
        n = 2 * d * m + m  # first encoder block: weight, mask, bias
        n += (self.encoder_layers - 1) * (2 * m * m + m)
        if self.variant != "ungated":
            n += mlp([m + d, self.gate_hidden, k])
        n += mlp([m] + [f] * self.fusion_layers) + mlp([d, r]) + mlp([f + r, f])
        n += mlp([f] + [self.trunk_width] * self.trunk_depth)
        lstm_in = self.trunk_width if self.trunk_depth > 0 else f
        n += 4 * h * (lstm_in + h + 2) + (self.lstm_layers - 1) * 4 * h * (2 * h + 2)
        head = [h, *self.head_hidden]
        n += 2 * mlp(head) + mlp([head[-1], len(self.action_nvec) * self.action_nvec[0]])
        return n + mlp([head[-1], 1])

    @property
    def num_groups(self) -> int:
        return len(self.groups)

    def replace(self, **changes: Any) -> PolicyConfig:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (the grouping as ``{name: [start, stop]}``)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["groups"] = self.groups.to_dict()
        out["head_hidden"] = list(self.head_hidden)
        out["input_gain"] = dict(self.input_gain)
        out["action_nvec"] = list(self.action_nvec)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        """Inverse of :meth:`to_dict`; unknown keys and values of the wrong type are an error."""
        return cls(**check_fields(cls, data, "policy"))


_FIELDS = dataclasses.fields(PolicyConfig)


#: Named presets. ``paper``: SPEC §5 exactly. ``cpu``: same structure, small widths, 1 trunk layer.
PRESETS: dict[str, PolicyConfig] = {
    "paper": PolicyConfig(),
    "cpu": PolicyConfig(
        embed_large=32,
        embed_small=16,
        gate_hidden=32,
        fusion_width=64,
        fusion_layers=1,
        raw_width=64,
        trunk_width=64,
        trunk_depth=1,
        lstm_hidden=64,
    ),
}


def policy_preset(
    name: str, *, variant: str = "unconstrained", groups: GroupSpec | None = None
) -> PolicyConfig:
    """The named preset with the gate ``variant`` and, optionally, another observation grouping."""
    if not isinstance(name, str) or name not in PRESETS:  # (a list: unhashable, TypeError)
        raise GatetraceError(f"policy preset must be one of {', '.join(PRESETS)}, got {name!r}")
    changes: dict[str, Any] = {"variant": variant}
    if groups is not None:
        changes["groups"] = groups
    return PRESETS[name].replace(**changes)
