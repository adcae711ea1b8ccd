"""ONNX export of one policy step, the recurrent state in and out (as ML-Agents exports a
recurrent model), with the gates as extra outputs.

Graph inputs:  ``obs [B, D]``, ``h [L, B, H]``, ``c [L, B, H]`` (zero them at an episode start).
Graph outputs: ``logits [B, A, n]``, ``value [B]``, ``gates [B, K]``, ``shares [B, K]``,
``weights [B, K]``, ``h_out``, ``c_out``. The batch size B is dynamic, every other size is
declared. The model's metadata (``metadata_props``) holds ``action_nvec`` and ``action_start``
as JSON lists: the env gets ``argmax(logits) + action_start`` (its MultiDiscrete ``start``);
``groups``, the observation grouping as a JSON ``{name: [start, stop]}`` object in the order of
the gates' columns, and ``variant``, the gate variant as a JSON string.
The names are gatetrace's own, not ML-Agents' (``obs_0``, ``recurrent_in``, …).
"""

from __future__ import annotations

import copy
import json
import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from gatetrace._io import atomic_path
from gatetrace.errors import GatetraceError, counted
from gatetrace.policy.network import GroupGatedPolicy

__all__ = ["ONNX_INPUTS", "ONNX_OUTPUTS", "export_onnx"]

ONNX_INPUTS = ("obs", "h", "c")
ONNX_OUTPUTS = ("logits", "value", "gates", "shares", "weights", "h_out", "c_out")

#: The opsets the step graph exports to: from 9 (the ungated variant's ones are a
#: ConstantOfShape, an opset-9 operator; the others export from 7) to the newest that torch's
#: exporter writes.
MIN_OPSET = 9
try:
    from torch.onnx._constants import ONNX_MAX_OPSET as MAX_OPSET
except ImportError:  # (a private module of torch's; its TorchScript exporter's newest opset)
    MAX_OPSET = 20


class _Step(nn.Module):
    def __init__(self, policy: GroupGatedPolicy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, obs: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        x, gates, shares, weights = self.policy._features(obs)
        out, (h2, c2) = self.policy.lstm(x.unsqueeze(0), (h, c))
        flat = out.squeeze(0)
        p = self.policy
        logits = p.policy_head(flat).view(-1, p.n_axes, p.n_choices)
        value = p.value_head(flat).squeeze(-1)
        return logits, value, gates, shares, weights, h2, c2


def export_onnx(
    policy: GroupGatedPolicy,
    path: str | os.PathLike[str],
    opset: int = 17,
    action_start: Sequence[int] | None = None,
) -> Path:
    """Write the step graph of ``policy`` to ``path`` atomically; returns the path.

    ``action_start``: the env's MultiDiscrete ``start``, one whole number per action axis (None:
    the start the policy's run trained on where a loader gave it one, ``policy.action_start``,
    else 0 on every axis), recorded in the model's metadata with ``action_nvec``."""
    if not isinstance(policy, GroupGatedPolicy):  # (an AttributeError of the exporter's)
        raise GatetraceError(
            "export_onnx takes a GroupGatedPolicy (a run's: gatetrace.train.checkpoint."
            f"load_policy(path)[0]), got {type(policy).__name__}; an SB3 model's policy is "
            "exported with SB3's own recipe (its docs, 'Exporting models')"
        )
    policy.check_float32()  # (a double policy was a RuntimeError of the exporter's trace)
    if isinstance(opset, bool) or not isinstance(opset, int | np.integer):
        # (a string was a TypeError of a comparison inside torch, true an opset of 1)
        raise GatetraceError(
            f"export_onnx opset must be a whole number in [{MIN_OPSET}, {MAX_OPSET}], got {opset!r}"
        )
    if not MIN_OPSET <= int(opset) <= MAX_OPSET:
        # (below 9 the exporter's onnx checker failed after printing the whole graph, above
        # the newest torch's RuntimeError)
        raise GatetraceError(
            f"export_onnx opset {int(opset)} is not one the step graph exports to: give a whole "
            f"number in [{MIN_OPSET}, {MAX_OPSET}] (default 17)"
        )
    opset = int(opset)
    cfg = policy.config
    axes_n = len(cfg.action_nvec)
    # (a loaded run's own start: the metadata of a run of start −1 said 0 without a word)
    own = policy.action_start
    start = (
        (list(own) if own is not None else [0] * axes_n) if action_start is None else action_start
    )
    if (
        isinstance(start, str | bytes)
        or not isinstance(start, Sequence | np.ndarray)
        or len(start) != axes_n
        or not all(isinstance(v, int | np.integer) and not isinstance(v, bool) for v in start)
    ):
        raise GatetraceError(
            f"export_onnx action_start must be {counted(axes_n, 'whole number')}, one per "
            f"action axis of action_nvec {list(cfg.action_nvec)}, got {action_start!r}"
        )
    start = [int(v) for v in start]
    # a CPU copy: the dummy inputs are CPU tensors (a policy on a GPU was traced with them),
    # and eval() is the copy's (it put the caller's policy in eval mode, in the middle of a
    # training loop say)
    step = _Step(copy.deepcopy(policy).cpu()).eval()
    batch = 2
    args = (
        torch.zeros(batch, cfg.obs_dim),
        torch.zeros(cfg.lstm_layers, batch, cfg.lstm_hidden),
        torch.zeros(cfg.lstm_layers, batch, cfg.lstm_hidden),
    )
    axes = {name: {0: "batch"} for name in ("obs", "logits", "value", "gates", "shares", "weights")}
    axes.update({name: {1: "batch"} for name in ("h", "c", "h_out", "c_out")})
    path = Path(path)
    # autocast off: the graph is float32 whatever block the caller exports in (under a
    # bfloat16 autocast the trace had bfloat16 products, and onnxruntime refused the file as
    # an invalid graph, which the export had written without a word)
    with (
        atomic_path(path) as tmp,
        warnings.catch_warnings(),
        torch.autocast("cpu", enabled=False),
    ):
        warnings.simplefilter("ignore")
        torch.onnx.export(
            step,
            args,
            str(tmp),
            input_names=list(ONNX_INPUTS),
            output_names=list(ONNX_OUTPUTS),
            dynamic_axes=axes,
            opset_version=opset,
            dynamo=False,
        )
        _declare_output_shapes(tmp, policy, start)
    return path


def _declare_output_shapes(path: Path, policy: GroupGatedPolicy, start: list[int]) -> None:
    """Write the outputs' static sizes into the graph at ``path``. The exporter leaves some of
    them symbolic (``Reshapelogits_dim_1``, and the ungated variant's gates of
    ``ConstantOfShapegates_dim_1`` groups), so a runtime reading the declared shapes did not
    learn A, n or K."""
    import onnx

    cfg = policy.config
    k, layers, hidden = cfg.num_groups, cfg.lstm_layers, cfg.lstm_hidden
    shapes = {
        "logits": ("batch", policy.n_axes, policy.n_choices),
        "value": ("batch",),
        "gates": ("batch", k),
        "shares": ("batch", k),
        "weights": ("batch", k),
        "h_out": (layers, "batch", hidden),
        "c_out": (layers, "batch", hidden),
    }
    model = onnx.load(str(path))
    for out in model.graph.output:
        dims = out.type.tensor_type.shape.dim
        for dim, size in zip(dims, shapes[out.name], strict=True):
            if isinstance(size, str):
                dim.dim_param = size
            else:
                dim.dim_value = size
    # the gates' columns are the groups in this order (an ONNX user could not tell which gate
    # was which group's, nor the variant that made them)
    props = (
        ("action_nvec", list(cfg.action_nvec)),
        ("action_start", start),
        ("groups", cfg.groups.to_dict()),
        ("variant", cfg.variant),
    )
    for key, value in props:
        entry = model.metadata_props.add()
        entry.key, entry.value = key, json.dumps(value)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
