"""Checkpoints and model files: safetensors only, written atomically, never unpickled.

Two kinds of file, told apart by the ``format`` entry of the safetensors metadata:

- ``gatetrace.model`` (``RUN_DIR/model.safetensors``): the network weights and the
  :class:`~gatetrace.policy.config.PolicyConfig` (JSON), enough to rebuild the policy.
- ``gatetrace.checkpoint`` (``RUN_DIR/checkpoints/ckpt_<update>.safetensors``): the weights, the
  Adam state, the RNG states, the counters, the episode outcomes so far and the whole run config,
  enough to continue the run exactly.

Every file carries a SHA-256 over its tensors, its format and its metadata (format version 2;
version 1 files, whose checksum covers the tensors only, are still read), so a damaged file is
reported, not half-loaded.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save

from gatetrace._fields import is_int
from gatetrace._io import _remove_folders, atomic_write_bytes
from gatetrace._memory import physical_memory
from gatetrace.errors import GatetraceError, check_kind
from gatetrace.policy.config import PolicyConfig
from gatetrace.policy.network import GroupGatedPolicy

__all__ = [
    "CHECKPOINT_FORMAT",
    "MODEL_FORMAT",
    "UnreadableFile",
    "check_buildable",
    "checkpoint_files",
    "checkpoint_update",
    "is_newer_version",
    "latest_checkpoint",
    "load_policy",
    "model_file",
    "parameter_count",
    "peek_file",
    "read_file",
    "recorded_run",
    "save_model",
    "state_mismatch",
    "write_file",
]


class UnreadableFile(GatetraceError):
    """:func:`read_file` could not read the file as one of its format: missing, not
    safetensors, another format or version, damaged (checksum), or without its metadata."""


MODEL_FORMAT = "gatetrace.model"
CHECKPOINT_FORMAT = "gatetrace.checkpoint"
FORMAT_VERSION = "2"
#: Versions read: 1 (checksum over the tensors), 2 (over the tensors, the format and the metadata).
READ_VERSIONS = ("1", "2")


def is_newer_version(version: Any) -> bool:
    """Whether ``version`` (a ``gatetrace_version`` a file records) names a later gatetrace
    release than this one (its first three numbers compared; anything else is not newer)."""
    from gatetrace import __version__

    def numbers(v: str) -> tuple[int, ...]:
        return tuple(int(x) for x in re.findall(r"\d+", v)[:3])

    return isinstance(version, str) and numbers(version) > numbers(__version__)


def _digest(
    tensors: dict[str, torch.Tensor], fmt: str | None = None, meta: str | None = None
) -> str:
    """SHA-256 over the tensors (version 1), and with ``fmt`` and ``meta`` over those too."""
    h = hashlib.sha256()
    for key in sorted(tensors):
        t = tensors[key].detach().contiguous().cpu()
        h.update(key.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    if fmt is not None and meta is not None:
        h.update(b"\0format\0" + fmt.encode() + b"\0meta\0" + meta.encode())
    return h.hexdigest()


def write_file(
    path: str | os.PathLike[str], tensors: dict[str, torch.Tensor], fmt: str, meta: dict[str, Any]
) -> None:
    """Write ``tensors`` and JSON ``meta`` as a safetensors file of format ``fmt``, atomically."""
    flat = {k: v.detach().contiguous().cpu().clone() for k, v in tensors.items()}
    text = json.dumps(meta, sort_keys=True, default=str)
    header = {
        "format": fmt,
        "format_version": FORMAT_VERSION,
        "sha256": _digest(flat, fmt, text),
        "meta": text,
    }
    atomic_write_bytes(path, _stable_header(save(flat, metadata=header)))


def _stable_header(data: bytes) -> bytes:
    """``data`` (a safetensors file) with its metadata entries in sorted order.

    The safetensors writer keeps the metadata in a hash map whose order changes from process
    to process, so the same tensors and metadata gave files with different bytes (and SHA-256s).
    The tensor entries are already in a fixed order (by alignment, then name); only the
    metadata is reordered, and the header is padded with spaces to 8 bytes as the writer does.
    """
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8 : 8 + n])
    if "__metadata__" in header:
        header["__metadata__"] = dict(sorted(header["__metadata__"].items()))
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode()
    text += b" " * (-len(text) % 8)
    return len(text).to_bytes(8, "little") + text + data[8 + n :]


def read_file(
    path: str | os.PathLike[str], fmt: str
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read a file written by :func:`write_file`, checking its format and checksum."""
    path = Path(path)
    if not path.is_file():
        raise UnreadableFile(f"no such {fmt} file: {path}")
    try:
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise UnreadableFile(f"{path} is not a readable safetensors file ({exc})") from None
    if header.get("format") != fmt:
        found = header.get("format", "no gatetrace format tag")
        raise UnreadableFile(f"{path} is not a {fmt} file (found {found})")
    version = header.get("format_version")
    if version not in READ_VERSIONS:
        newer = ""
        if isinstance(version, str) and version.isdigit() and int(version) > int(FORMAT_VERSION):
            newer = ": it was written by a newer gatetrace, which reads it (upgrade to use it)"
        raise UnreadableFile(
            f"{path} has format version {version}, this gatetrace reads versions "
            f"{', '.join(READ_VERSIONS)}{newer}"
        )
    text = header.get("meta")
    digest = _digest(tensors) if version == "1" else _digest(tensors, fmt, str(text))
    if digest != header.get("sha256"):
        what = "tensors" if version == "1" else "tensors and metadata"
        raise UnreadableFile(f"{path} is damaged: its {what} do not match the stored checksum")
    try:
        meta = json.loads(header["meta"])
    except (KeyError, json.JSONDecodeError):
        raise UnreadableFile(f"{path} has no readable metadata") from None
    if not isinstance(meta, dict):
        raise UnreadableFile(f"{path}: its metadata is not a JSON object")
    return tensors, meta


def peek_file(path: str | os.PathLike[str]) -> tuple[dict[str, int], dict[str, Any]] | None:
    """The numbers each tensor of the safetensors file ``path`` holds and its JSON metadata
    (``{}`` where it has none that reads), from the file's header alone: nothing is loaded nor
    checked (:func:`read_file` does that). None where the header cannot be read."""
    try:
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
            sizes = {k: math.prod(f.get_slice(k).get_shape()) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError):
        return None
    try:
        meta = json.loads(header.get("meta", ""))
    except (TypeError, ValueError):
        meta = {}
    return sizes, meta if isinstance(meta, dict) else {}


def save_model(
    path: str | os.PathLike[str], policy: GroupGatedPolicy, extra: dict[str, Any] | None = None
) -> None:
    """Write the policy's weights and config as a ``gatetrace.model`` file (``path`` first, as
    :func:`load_policy` reads it; the arguments swapped are one error saying so)."""
    if isinstance(path, GroupGatedPolicy):
        raise GatetraceError("save_model takes (path, policy), got the policy first")
    check_kind(policy, GroupGatedPolicy, "the policy to save", "load_policy(path)[0] or a new one")
    meta = {"policy": policy.config.to_dict(), **(extra or {})}
    write_file(
        path, {k: v.detach().cpu() for k, v in policy.state_dict().items()}, MODEL_FORMAT, meta
    )


def recorded_run(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The run config a model file records (its ``run`` entry, which a training run writes)
    or a checkpoint (its ``config``), from the file's header alone: nothing is loaded nor
    checked (:func:`load_policy` does that). None where the file records none (a model file
    written by :func:`save_model` without it), is not there or its header does not read."""
    if not Path(path).is_file():
        return None
    try:
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
    except (SafetensorError, OSError, ValueError, RuntimeError):
        return None
    try:
        meta = json.loads(header.get("meta", ""))
    except (TypeError, ValueError):
        return None
    key = {MODEL_FORMAT: "run", CHECKPOINT_FORMAT: "config"}.get(header.get("format"))
    run = meta.get(key) if key is not None and isinstance(meta, dict) else None
    return run if isinstance(run, dict) else None


_CHECKPOINT_NAME = re.compile(r"ckpt_(\d+)\.safetensors")


def checkpoint_files(run_dir: str | os.PathLike[str]) -> list[Path]:
    """A run folder's checkpoints, ``checkpoints/ckpt_<update>.safetensors``, oldest first (by
    their update number; other files there, a ``ckpt_backup.safetensors`` kept by hand, say,
    are none of them: sorted by name, one was the newest and resumed from)."""
    folder = Path(run_dir, "checkpoints")
    found = [(checkpoint_update(p), p) for p in folder.glob("ckpt_*.safetensors")
             if _CHECKPOINT_NAME.fullmatch(p.name)]  # fmt: skip
    return [p for _, p in sorted(found)]


def checkpoint_update(path: str | os.PathLike[str]) -> int:
    """The update number a checkpoint's name ``ckpt_<update>.safetensors`` gives, or -1 for a
    file of another name (none of :func:`checkpoint_files`)."""
    m = _CHECKPOINT_NAME.fullmatch(Path(path).name)
    return int(m.group(1)) if m else -1


def make_run_folder(run_dir: Path) -> list[Path]:
    """Make the run folder ``run_dir`` and its missing parents (``mkdir(parents=True,
    exist_ok=True)``, whose errors it raises); returns the folders that were missing, outermost
    first, for :func:`discard_unstarted`."""
    missing = [d for d in (run_dir, *run_dir.parents) if not d.exists()]
    run_dir.mkdir(parents=True, exist_ok=True)
    return missing[::-1]


def discard_unstarted(run_dir: Path, made: list[Path]) -> None:
    """After a failed start, remove the run folder ``run_dir`` where the failed call made it
    (``made``: the folders it made for it, outermost first, as :func:`make_run_folder` returns
    them) and it holds no checkpoint, so nothing half-written stays (before, a run that failed
    at its first step left a folder of a config.json and TensorBoard events, with nothing to
    resume); the folders made above it go too where empty. A folder that was there before, or
    a run with checkpoints, stays."""
    if not made or made[-1] != run_dir or checkpoint_files(run_dir):
        return
    shutil.rmtree(run_dir, ignore_errors=True)
    _remove_folders(made[:-1])


def latest_checkpoint(run_dir: str | os.PathLike[str]) -> Path | None:
    """Newest checkpoint of a run folder (:func:`checkpoint_files`), or ``None``."""
    files = checkpoint_files(run_dir)
    return files[-1] if files else None


def _policy_from(
    tensors: dict[str, torch.Tensor], policy_meta: dict[str, Any], prefix: str, source: Path
) -> GroupGatedPolicy:
    if not isinstance(policy_meta, dict):
        raise GatetraceError(f"{source}: its policy metadata is not a JSON object")
    try:
        config = PolicyConfig.from_dict(policy_meta)
    except GatetraceError as exc:
        raise GatetraceError(f"{source}: {exc}") from None
    state = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
    # before the network is built: a forged or damaged config of huge widths allocated its
    # weights (an out-of-memory kill, or minutes of initialising) before the shapes were compared
    check_buildable(config, sum(t.numel() for t in state.values()), source)
    policy = GroupGatedPolicy(config)
    reason = state_mismatch(policy.state_dict(), state)
    if reason is not None:
        raise GatetraceError(f"{source} does not match its stored policy config: it {reason}")
    try:
        policy.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise GatetraceError(
            f"{source} does not match its stored policy config ({' '.join(str(exc).split())})"
        ) from None
    policy.eval()
    return policy


def parameter_count(config: PolicyConfig) -> int:
    """Numbers of the state a :class:`GroupGatedPolicy` of ``config`` stores in a file (its
    parameters), from the config alone: its ``num_weights`` less the group encoders' block
    masks, which are not stored (a test keeps it equal to the built network's)."""
    d, m = config.obs_dim, sum(config.embed_dims)
    return config.num_weights - d * m - (config.encoder_layers - 1) * m * m


#: Bytes a weight of a loaded policy takes (float32).
BYTES_PER_LOADED_WEIGHT = 4


def check_buildable(
    config: PolicyConfig, stored: int, source: Any, have: int | None = None
) -> None:
    """Refuse, before anything is allocated, to build the network of ``config`` for a file
    (``source``) whose tensors hold ``stored`` numbers, where it would be much larger than
    them (more than twice and a million weights more: a forged or damaged config, whose
    network was built before its shapes were compared, minutes or an out-of-memory kill), or
    too large for the memory here (``have`` bytes, default the machine's). A network no
    larger is built, and the tensors that do not fit it named (:func:`state_mismatch`)."""
    want = parameter_count(config)
    if want > 2 * stored + 2**20:
        raise GatetraceError(
            f"{source} does not match its stored policy config: the config describes a network "
            f"of {want:,} weights, the file's tensors hold {stored:,}"
        )
    have = physical_memory() if have is None else have
    need = config.num_weights * BYTES_PER_LOADED_WEIGHT
    if have is not None and need > have:
        raise GatetraceError(
            f"{source}: its policy's {config.num_weights:,} weights need about "
            f"{need / 2**30:.1f} GiB to load, more than the {have / 2**30:.1f} GiB of memory here"
        )


def state_mismatch(
    want: dict[str, torch.Tensor], got: dict[str, torch.Tensor], shown: int = 3
) -> str | None:
    """How the tensors ``got`` of a file differ from the state ``want`` of the network that is
    to take them (missing and unknown names, other shapes; the first ``shown`` of each), or
    None when they fit. torch's own error put these below a first line that names none."""
    missing = [k for k in want if k not in got]
    unknown = [k for k in got if k not in want]
    shapes = [
        f"{k} {list(got[k].shape)} in the file, {list(want[k].shape)} in the network"
        for k in want
        if k in got and got[k].shape != want[k].shape
    ]
    parts = []
    for verb, items in (("lacks", missing), ("has no place for", unknown), ("holds", shapes)):
        if items:
            more = f" and {len(items) - shown} more" if len(items) > shown else ""
            parts.append(f"{verb} {', '.join(items[:shown])}{more}")
    return "; ".join(parts) or None


def model_file(path: str | os.PathLike[str]) -> Path:
    """The file :func:`load_policy` reads for ``path``: a run folder's ``model.safetensors`` if
    present, else its newest checkpoint; a file path as it is."""
    path = Path(path)
    if path.is_dir():
        model = path / "model.safetensors"
        found = model if model.is_file() else latest_checkpoint(path)
        if found is None:
            if (path / "pipeline.json").is_file():  # (its runs lie one level down)
                runs = sorted(p.parent.name for p in (path / "train").glob("*/model.safetensors"))
                raise GatetraceError(
                    f"{path} is a pipeline folder (its pipeline.json), whose runs are in "
                    f"{path / 'train'}/<variant>/ ({', '.join(runs) or 'none trained yet'}): "
                    "name one of them"
                )
            raise GatetraceError(f"{path} holds neither model.safetensors nor a checkpoint")
        return found
    return path


def _other_model(path: Path) -> str:
    """What a file that is no safetensors file may be instead, for :func:`load_policy`'s
    refusal (before, an SB3 model's .zip and an ONNX export were "header too large", no more)."""
    try:
        with path.open("rb") as f:
            head = f.read(4)
    except OSError:
        return ""
    runs = "; give a run folder or its model.safetensors"
    if head == b"PK\x03\x04":
        return (
            ": it is a zip archive, such as a Stable-Baselines3 model's, which gatetrace does not "
            "load as a policy (record an SB3 model's traces in Python: "
            "gatetrace.policy.sb3.Sb3Policy and rollout_env, docs/policy.md)" + runs
        )
    if head == b"PAR1":
        return ": it is a Parquet file, such as a trace file, not a model" + runs
    if path.suffix.lower() == ".onnx":
        return ": it is an ONNX export, which gatetrace writes but does not read back" + runs
    return ""


def load_policy(path: str | os.PathLike[str]) -> tuple[GroupGatedPolicy, PolicyConfig]:
    """Rebuild a trained policy from a model file, a checkpoint file or a run folder.

    A run folder gives ``RUN_DIR/model.safetensors`` if present, else its newest checkpoint.
    The policy is returned in eval mode on the CPU; nothing is unpickled. It carries the
    MultiDiscrete action start its run trained on (``policy.action_start``: the run's recorded
    ``action_start``; for a run made before it was recorded, 0 on every axis on the urban drone
    env, else None, not known, as for a model file saved without a run) and the file it was
    read from (``policy.loaded_from``).
    """
    path = model_file(path)
    if not path.is_file():
        raise GatetraceError(f"no such model file or run folder: {path}")
    try:
        with safe_open(str(path), framework="pt") as f:
            fmt = (f.metadata() or {}).get("format")
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise GatetraceError(
            f"{path} is not a readable safetensors file ({exc}){_other_model(path)}"
        ) from None
    if fmt == CHECKPOINT_FORMAT:
        tensors, meta = read_file(path, CHECKPOINT_FORMAT)
        config = meta.get("config")
        if not isinstance(config, dict) or "policy" not in config:
            raise GatetraceError(f"{path}: its metadata lacks the run config's policy section")
        policy = _policy_from(tensors, config["policy"], "model.", path)
        # (a checkpoint holds its action_start beside its run config)
        run: Any = (
            {**config, "action_start": meta["action_start"]} if "action_start" in meta else config
        )
    elif fmt == MODEL_FORMAT:
        tensors, meta = read_file(path, MODEL_FORMAT)
        if "policy" not in meta:
            raise GatetraceError(f"{path}: its metadata lacks the policy config")
        policy = _policy_from(tensors, meta["policy"], "", path)
        run = meta.get("run")  # (None: saved by save_model without a run)
    else:
        raise GatetraceError(f"{path} is neither a gatetrace model nor a gatetrace checkpoint")
    policy.action_start = _recorded_start(run, len(policy.config.action_nvec), path)
    policy.loaded_from = str(path)
    return policy, policy.config


def _recorded_start(run: Any, axes: int, path: Path) -> tuple[int, ...] | None:
    """The MultiDiscrete action start the run of the file ``path`` trained on (``run``: its
    run config, with the ``action_start`` the run records, one whole number per action axis,
    else one error naming the file). A run made before the start was recorded: 0 on every
    axis where its config names an urban drone env (``env``: what ``gatetrace train`` runs,
    the shipped pretrained runs among them; that env starts at 0), else None, as for a model
    file saved without a run (``run`` None): not known (an earlier trainer added an own env's
    start all the same, so, as ``Trainer.load_checkpoint``, nothing is assumed)."""
    if not isinstance(run, dict):
        return None
    if "action_start" not in run:
        return (0,) * axes if run.get("env") else None
    start = run["action_start"]
    if not (isinstance(start, list) and len(start) == axes and all(is_int(v) for v in start)):
        raise GatetraceError(
            f"{path}: its action_start must be a list of {axes} whole numbers (the env's "
            f"MultiDiscrete start per action axis), got {start!r}"
        )
    return tuple(start)
