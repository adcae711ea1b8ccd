"""Replay a trace file's recorded observations through the policy that recorded them.

Every trajectory's observation sequence is fed to the policy from a zero recurrent state, one
decision step at a time for all trajectories at once (the way ``gatetrace rollout`` flew them),
so the replay yields the state that entered every step, h_{t−1} and c_{t−1}: what the step
ablation and the attributions hold fixed. The replay is checked: its action probabilities must
reproduce the recorded ones (:data:`PROB_TOLERANCE`), else the trace was not recorded by this
policy and nothing measured on it would be about the policy that flew it.

The replay runs first on the caller's torch thread count, and only where that misses the
tolerance, on the count that the rollout recorded (the metadata's ``extra.torch_threads``,
:func:`recorded_threads`; not where a trajectory's first step, from the zero state, misses it
already: no recurrence carries rounding there), the caller's restored afterwards in every
case: the products' rounding depends on the count, and carried through the recurrence it is
what separates a replay from its rollout (on the shipped quick traces, recorded on 2 threads
and replayed on 1, up to 3.4e-5, well inside the tolerance, and at most 4.3e-9 at the first
steps; on 2, exactly 0), while a step on more threads than the caller has free can be many
times slower. :attr:`Replay.threads` is the count of the
accepted replay, :attr:`Replay.attempts` every try's count and largest error. A trace that does
not record the count (one written before it was recorded, by a flight whose count changed, on
a GPU, or by other tools) is replayed on the caller's count only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from gatetrace.errors import GatetraceError, check_kind
from gatetrace.trace.schema import Traces

__all__ = [
    "FIRST_STEP_BOUND",
    "PROB_TOLERANCE",
    "Replay",
    "check_trace_of",
    "recorded_threads",
    "replay",
]

#: A trajectory's first step off by more than this is not the thread count's doing, and the
#: replay is not retried on another count: from the zero state no recurrence carries the
#: rounding, which changes only float32's last places there (on the quick traces of the
#: shipped runs, recorded on 2 threads and replayed on 1, at most 4.3e-9; on 10 trajectories
#: of the shipped unconstrained policy flown in the tests, 3.2e-7).
FIRST_STEP_BOUND = 1e-4

#: The largest difference allowed between a replayed and a recorded action probability. The
#: rollout's single steps and the replay's compute the same function in float32; the recorded
#: probabilities are float32 too (their rounding is 6e-8 at 1).
PROB_TOLERANCE = 1e-4


@dataclass
class Replay:
    """The replay of a trace file's ``R`` rows (in the file's order).

    Attributes (shapes): ``obs`` ``[R, D]``; ``actions`` ``[R, A]`` (the recorded actions);
    ``state_h``, ``state_c`` ``[R, L, H]``: the recurrent state that entered each row's step
    (zeros at a trajectory's step 0), on the policy's device (where the ablation and the
    attributions feed it back; everything else is on the CPU); ``logits`` ``[R, A, C]``,
    ``value`` ``[R]``, ``gates``, ``shares`` ``[R, K]``: the policy's outputs on the replay;
    ``slices``: ``{trajectory id: row slice}``; ``max_prob_error``: the largest |replayed −
    recorded| action probability; ``threads``: the torch thread count the accepted replay ran
    on; ``attempts``: ``(threads, max_prob_error)`` of every try, in order (one, or two where
    the caller's count missed the tolerance and the recorded count was tried).
    """

    obs: torch.Tensor
    actions: torch.Tensor
    state_h: torch.Tensor
    state_c: torch.Tensor
    logits: torch.Tensor
    value: torch.Tensor
    gates: torch.Tensor
    shares: torch.Tensor
    slices: dict[int, slice]
    max_prob_error: float
    threads: int = 1
    attempts: tuple[tuple[int, float], ...] = ()

    @property
    def n_rows(self) -> int:
        return int(self.obs.shape[0])


def check_replay_arguments(policy: object, traces: object) -> None:
    """Refuse (one :class:`GatetraceError` naming the argument) a ``policy`` that cannot be
    called or has no ``config`` or ``initial_state`` (a run's path:
    :func:`gatetrace.explain.load_run` reads it) or ``traces`` that are no :class:`Traces` (a
    path: ``read_traces``); each was an ``AttributeError`` from inside. As ``rollout``'s check,
    it asks for what the replay uses, not for a torch module: a stand-in policy with those (on
    another device, in the tests) was refused as no policy."""
    if (
        not callable(policy)
        or not hasattr(policy, "config")
        or not callable(getattr(policy, "initial_state", None))
    ):
        raise GatetraceError(
            "the policy must be a GroupGatedPolicy (a run's: gatetrace.explain.load_run(path)[0]"
            f"; explain_run takes the run's path), got {type(policy).__name__}"
        )
    check_kind(traces, Traces, "the traces to replay", "read_traces(path)")


def check_trace_of(
    traces: Traces, policy: torch.nn.Module, model_sha256: str | None, where: str
) -> None:
    """Refuse (one :class:`GatetraceError`) a trace that this policy did not record or cannot
    read: another model's checksum in its metadata, other observation groups, other actions."""
    check_replay_arguments(policy, traces)
    meta = traces.meta
    cfg = policy.config
    sb3 = (meta.config or {}).get("sb3")
    if isinstance(sb3, dict):  # (it was replayed, and refused as "not recorded by this policy")
        raise GatetraceError(
            f"{where} was recorded by a Stable-Baselines3 model "
            f"({sb3.get('algorithm', 'of an unnamed algorithm')}, through Sb3Policy), not by a "
            "gatetrace policy: explain replays the traces of gatetrace's own runs only (the "
            "trace's gates are analysed and reported as any: gatetrace analyze, gatetrace report)"
        )
    if meta.model_sha256 is not None and model_sha256 is not None:
        if meta.model_sha256 != model_sha256:
            raise GatetraceError(
                f"{where} was recorded by another model (checksum {meta.model_sha256[:12]}…, "
                f"the model given has {model_sha256[:12]}…); give the run that recorded it"
            )
    if meta.groups != cfg.groups:
        raise GatetraceError(
            f"{where} has the observation groups {meta.groups.to_dict()}, the policy "
            f"{cfg.groups.to_dict()}; give the run that recorded it"
        )
    if tuple(meta.action_nvec) != tuple(cfg.action_nvec):
        raise GatetraceError(
            f"{where} has actions of {list(meta.action_nvec)} choices, the policy "
            f"{list(cfg.action_nvec)}; give the run that recorded it"
        )


def recorded_threads(traces: Traces, where: str = "the trace") -> int | None:
    """The torch thread count the rollout of ``traces`` ran on (its metadata's
    ``extra.torch_threads``), or None where it is not recorded; one :class:`GatetraceError`
    for a value that is not a whole number in [1, 1024]."""
    n = (traces.meta.extra or {}).get("torch_threads")
    if n is None:
        return None
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 1024:
        raise GatetraceError(
            f"{where} records torch_threads {n!r} in its metadata, not a whole number in [1, 1024]"
        )
    return n


def replay(policy: torch.nn.Module, traces: Traces, where: str = "the trace") -> Replay:
    """Replay every trajectory of ``traces`` through ``policy`` (eval mode, no gradients) and
    check the replay against the recorded action probabilities (:data:`PROB_TOLERANCE`): on
    the caller's torch thread count first and, only where that misses the tolerance, once more
    on the count its rollout recorded (:func:`recorded_threads`), the caller's restored
    afterwards (also when the trace is refused); see the module docstring."""
    from gatetrace.trace.rollout import policy_device

    check_replay_arguments(policy, traces)
    recorded = recorded_threads(traces, where)
    own = torch.get_num_threads()
    device = policy_device(policy)
    # (a policy on another device than the CPU does not compute on the CPU's threads: another
    # count changes nothing there, and a retry on it would be a second replay for nothing)
    on_cpu = device.type == "cpu"
    counts = [own] if recorded is None or recorded == own or not on_cpu else [own, recorded]
    attempts: list[tuple[int, float]] = []
    try:
        for n in counts:
            if torch.get_num_threads() != n:
                torch.set_num_threads(n)
            rep, worst_row, first = _replay(policy, traces, where)
            attempts.append((n, rep.max_prob_error))
            if rep.max_prob_error <= PROB_TOLERANCE:
                rep.threads, rep.attempts = n, tuple(attempts)
                return rep
            if first > FIRST_STEP_BOUND:  # (no thread count can help)
                break
    finally:
        if torch.get_num_threads() != own:
            torch.set_num_threads(own)
    tries = " and ".join(f"{e:.3g} on {n} thread{'s' * (n != 1)}" for n, e in attempts)
    if not on_cpu:
        tries = f"{attempts[0][1]:.3g} on {device}"
    last = "the last try's " if len(attempts) > 1 else "the "
    skipped = ""
    if len(attempts) < len(counts):
        skipped = (
            f"; not retried on the recorded {counts[-1]} threads: a trajectory's first step, "
            f"from the zero state, is off by {first:.3g} already, which no thread count changes"
        )
    elif not on_cpu and recorded is not None:
        skipped = (
            f"; the trace was flown on the CPU, whose products round otherwise than {device}'s: "
            "the policy on the CPU may replay it"
        )
    raise GatetraceError(
        f"{where}: replaying its observations through the policy does not reproduce the "
        f"recorded action probabilities (off by {tries}, {last}largest at trajectory "
        f"{int(traces.trajectory[worst_row])}, step {int(traces.step[worst_row])}; at most "
        f"{PROB_TOLERANCE:g} is allowed{skipped}): it was not recorded by this policy"
    )


def _replay(policy: torch.nn.Module, traces: Traces, where: str) -> tuple[Replay, int, float]:
    """One replay on the current thread count, the row of its largest probability error and
    the largest error of the trajectories' first steps (refused here only where the
    probabilities are not numbers)."""
    policy.eval()
    slices = traces.slices()
    ids = list(slices)
    lengths = np.array([slices[i].stop - slices[i].start for i in ids])
    n, t_max = len(ids), int(lengths.max())
    d = traces.obs.shape[1]
    obs_rows = torch.as_tensor(np.asarray(traces.obs, dtype=np.float32))
    # [T, N, D], each trajectory's rows, its last observation repeated past its end (the padded
    # steps come after every real one and are dropped)
    seq = torch.empty(t_max, n, d)
    for j, i in enumerate(ids):
        s = slices[i]
        seq[: lengths[j], j] = obs_rows[s]
        seq[lengths[j] :, j] = obs_rows[s.stop - 1]
    # the inputs go to the policy's device and its outputs come back to the CPU, as a rollout
    # flies it (a policy on a GPU was torch's error of tensors on two devices); the states stay
    # there, where the ablation and the attributions feed them to it again
    from gatetrace.trace.rollout import frozen_weights, policy_device

    device = policy_device(policy)
    seq = seq.to(device)
    layers, hidden = policy.config.lstm_layers, policy.config.lstm_hidden
    hs = torch.empty(t_max, layers, n, hidden, device=device)
    cs = torch.empty_like(hs)
    logits, values, gates, shares = [], [], [], []
    state = policy.initial_state(n)
    start = torch.ones(n, dtype=torch.bool, device=device)
    later = torch.zeros(n, dtype=torch.bool, device=device)
    with torch.no_grad(), frozen_weights(policy):
        for t in range(t_max):
            hs[t], cs[t] = state  # (the zero state at step 0, where the forward resets too)
            out = policy(seq[t], state, start)
            state, start = out.state, later
            # (kept on the device, and brought to the CPU once below: a copy of each output
            # at every step was a wait for the device at every step)
            logits.append(out.logits)
            values.append(out.value)
            gates.append(out.gates)
            shares.append(out.shares)
    # back to the file's rows: trajectory j's steps 0 … T_j − 1 at slices[ids[j]]
    tt = np.concatenate([np.arange(m) for m in lengths])
    jj = np.concatenate([np.full(m, j) for j, m in enumerate(lengths)])
    order = np.concatenate([np.arange(slices[i].start, slices[i].stop) for i in ids])
    inv = np.empty_like(order)
    inv[order] = np.arange(order.size)
    tt, jj = torch.as_tensor(tt[inv]), torch.as_tensor(jj[inv])
    lg = torch.stack(logits).cpu()[tt, jj]
    probs = torch.softmax(lg, dim=-1).numpy().astype(np.float64)
    recorded = np.asarray(traces.action_probs, dtype=np.float64)
    c = probs.shape[-1]
    err = np.abs(probs - recorded[..., :c])
    worst = float(np.nanmax(err)) if err.size else 0.0
    if not math.isfinite(worst) or not np.all(np.isfinite(recorded[..., :c])):
        raise GatetraceError(f"{where} holds action probabilities that are not numbers")
    r = int(np.unravel_index(int(np.argmax(err)), err.shape)[0]) if err.size else 0
    firsts = [slices[i].start for i in ids]
    first = float(err[firsts].max()) if err.size else 0.0
    tt_on, jj_on = tt.to(device), jj.to(device)
    return (
        Replay(
            obs=obs_rows,
            actions=torch.as_tensor(np.asarray(traces.action, dtype=np.int64)),
            state_h=hs[tt_on, :, jj_on].contiguous(),
            state_c=cs[tt_on, :, jj_on].contiguous(),
            logits=lg,
            value=torch.stack(values).cpu()[tt, jj],
            gates=torch.stack(gates).cpu()[tt, jj],
            shares=torch.stack(shares).cpu()[tt, jj],
            slices=slices,
            max_prob_error=worst,
        ),
        r,
        first,
    )
