"""The whole pipeline: train the three variants → rollouts → analysis → report.

``gatetrace run`` calls :func:`run_pipeline`. Every stage reads its inputs from the pipeline
folder and writes its products there (layout in docs/architecture.md), so a stage can be rerun
alone (``--stage``) and an interrupted pipeline picks up where it stopped: a finished product is
kept, an unfinished training run is resumed from its newest checkpoint.

Budgets (:data:`BUDGETS`):

- ``quick``: the README's main job. Training starts from the small pretrained checkpoints that
  ship with the package (made by ``gatetrace train``, remade by ``scripts/make_pretrained.sh``);
  their training logs come with them, so the convergence figures are real. Then 10 rollouts per
  variant, the analysis and the report: a few minutes on 2 cores.
- ``full``: trains the three variants from scratch with the ``cpu`` preset on the built-in city,
  with the ``sharp`` recipe (as the shipped runs), for the whole 4M env steps.
- ``paper``: the paper's network and PPO settings (``paper`` preset); a GPU is advisable.

``env_overrides`` (``gatetrace run --env-set FIELD=JSON``) changes the env of the budgets that
train, e.g. ``city`` to fly your own site (a GeoJSON file); the rollouts fly the env each run was
trained in. The ``quick`` budget's runs were trained on the built-in city, so it takes none.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gatetrace.errors import GatetraceError

__all__ = [
    "BUDGETS",
    "STAGES",
    "VARIANTS",
    "Budget",
    "recorded_state",
    "run_pipeline",
    "unrecorded_products",
]

VARIANTS: tuple[str, ...] = ("ungated", "constrained", "unconstrained")
"""The three networks of the paper (§4.1), in the order of its figures."""

STAGES: tuple[str, ...] = ("train", "rollout", "analyze", "explain", "report")
"""Pipeline stages in data-flow order."""


@dataclass(frozen=True)
class Budget:
    """How much work each stage does."""

    name: str
    """Budget name."""
    preset: str
    """Network and PPO preset of the training runs (``cpu`` or ``paper``)."""
    pretrained: bool
    """Start from the shipped pretrained runs instead of training from scratch."""
    total_steps: int | None
    """Environment steps per training run; None: the preset's default."""
    trajectories: int
    """Inference trajectories recorded per variant (the paper: 10)."""
    env_preset: str = "default"
    """Environment preset the runs train and fly on (``default``: the built-in city)."""
    recipe: str | None = None
    """Training recipe (``gatetrace.train.run.RECIPES``) of runs trained from scratch."""
    stop_at_rolling: float | None = None
    """Stop a training run early at this rolling success rate."""


BUDGETS: dict[str, Budget] = {
    "quick": Budget("quick", preset="cpu", pretrained=True, total_steps=None, trajectories=10),
    "full": Budget(
        "full",
        preset="cpu",
        pretrained=False,
        total_steps=4_000_000,
        trajectories=10,
        recipe="sharp",
    ),
    "paper": Budget("paper", preset="paper", pretrained=False, total_steps=None, trajectories=10),
}


def _say(echo: Callable[[str], None] | None, msg: str) -> None:
    if echo is not None:
        echo(msg)


def _train(
    out: Path,
    budget: Budget,
    variant: str,
    seed: int,
    threads: int | None,
    progress: bool,
    echo: Callable[[str], None] | None,
    env_overrides: Mapping[str, Any],
) -> None:
    from gatetrace.train.checkpoint import latest_checkpoint
    from gatetrace.train.pretrained import pretrained_run
    from gatetrace.train.run import extended_short_of_its_end, resume_run, start_run

    run_dir = out / "train" / variant
    shutil.rmtree(_discarded(run_dir), ignore_errors=True)  # (what a kill left of a discard)
    # (a run extended with train --resume --total-steps and stopped short of its new end keeps
    # the model of its old end: it was kept as finished, and that model flown)
    # (and a model file that its loader refuses, damaged: it was kept, and the rollout failed)
    extended = extended_short_of_its_end(run_dir)
    damaged = None if extended else _damaged_model(run_dir)
    if damaged is None and budget.pretrained and not extended:
        damaged = _unlike_pretrained(run_dir, variant)  # (a file of the copy deleted or edited)
    if damaged is None and (run_dir / "model.safetensors").is_file() and not extended:
        _say(echo, f"train   {variant}: finished run kept ({run_dir})")
        return
    if damaged is not None:  # (only the pretrained copy gets here: _check_run_folders)
        _say(echo, f"train   {variant}: {damaged}; copying the pretrained run again")
        started = False
    else:
        started = (run_dir / "config.json").is_file()
    if budget.pretrained:
        if started:
            # an unfinished training run (of a budget that trains): never discarded unasked
            raise GatetraceError(
                f"{run_dir} holds an unfinished training run; finish it with the budget that "
                "started it, or pass --force to replace it with the pretrained run"
            )
        from gatetrace._io import _make_folders, _remove_folders

        src = pretrained_run(variant)
        tmp = run_dir.with_name(f".{variant}.copy")
        shutil.rmtree(tmp, ignore_errors=True)
        made = _make_folders(run_dir.parent)
        try:
            shutil.copytree(src, tmp, ignore=shutil.ignore_patterns("__pycache__"))
            if run_dir.exists():
                _discard(run_dir)
            tmp.rename(run_dir)
        except BaseException:  # (Ctrl-C, SIGTERM, a full disk: no half copy left behind)
            shutil.rmtree(tmp, ignore_errors=True)
            _remove_folders(made)
            raise
        _say(echo, f"train   {variant}: pretrained run copied to {run_dir}")
        return
    if started and latest_checkpoint(run_dir) is not None:
        _say(echo, f"train   {variant}: resuming {run_dir}")
        with _stop_if_interrupted(run_dir, variant, echo):
            resume_run(run_dir, progress=progress, threads=threads)
        return
    if run_dir.exists():
        # interrupted before its first checkpoint (demonstrations, cloning): nothing to resume
        _say(echo, f"train   {variant}: {run_dir} has no checkpoint yet; starting it again")
        _discard(run_dir)
    _say(echo, f"train   {variant}: training ({budget.preset} preset) into {run_dir}")
    with _stop_if_interrupted(run_dir, variant, echo):
        start_run(
            run_dir,
            variant=variant,
            preset=budget.preset,
            seed=seed,
            total_steps=budget.total_steps,
            env_preset=budget.env_preset,
            env_overrides=dict(env_overrides),
            recipe=budget.recipe,
            stop_at_rolling=budget.stop_at_rolling,
            threads=1 if threads is None else threads,
            progress=progress,
        )


def _damaged_model(run_dir: Path) -> str | None:
    """Why the model file of the run in ``run_dir`` cannot be flown (its loader's check: the
    format, the checksum over its tensors and metadata), or None where it reads or there is
    none. A truncated or altered model file was kept as a finished run, and the rollout
    stage failed on it after flying the variants before it."""
    from gatetrace.train.checkpoint import MODEL_FORMAT, UnreadableFile, read_file

    model = run_dir / "model.safetensors"
    if not model.is_file():
        return None
    try:
        read_file(model, MODEL_FORMAT)
    except UnreadableFile as exc:
        return str(exc)
    return None


def _unlike_pretrained(run_dir: Path, variant: str) -> str | None:
    """Why the folder ``run_dir``, a copy of the shipped pretrained run of ``variant`` that the
    quick budget made, is no longer a whole copy of the pretrained run this version ships: a
    file of it missing, or changed (by hand, or copied by another gatetrace version whose
    shipped run differs: ``…/summary.json is missing``, ``…/metrics.csv differs from the
    pretrained run this gatetrace version ships (edited, or copied by another version)``);
    None where it is whole, and where it is no such copy (a checkpoint in it, so a run trained
    there; neither its model file nor its ``config.json`` that of the shipped run). A copy
    that had lost its model file was refused as an unfinished training run "of another
    budget"; one that had lost its ``metrics.csv``, ``summary.json`` or ``config.json`` was
    kept, and the report left that variant out of its convergence table or counted it at the
    metrics rows. Each file is read once, and only where its size is the shipped one's."""
    from gatetrace.train.checkpoint import latest_checkpoint
    from gatetrace.train.pretrained import pretrained_run

    if not run_dir.is_dir() or latest_checkpoint(run_dir) is not None:
        return None
    src = pretrained_run(variant)
    names = sorted(p.name for p in src.iterdir() if p.is_file())
    differs = (
        "differs from the pretrained run this gatetrace version ships (edited, or copied by "
        "another version)"
    )
    unlike: dict[str, str] = {}  # (the files that are not the shipped run's, and how)
    for name in names:
        mine, theirs = run_dir / name, src / name
        try:
            if not mine.is_file():
                unlike[name] = "is missing"
            elif mine.stat().st_size != theirs.stat().st_size or (
                mine.read_bytes() != theirs.read_bytes()
            ):
                unlike[name] = differs
        except OSError:
            unlike[name] = differs
    if all(n in unlike for n in ("model.safetensors", "config.json") if n in names):
        return None  # (not the quick budget's copy: a run of one's own, kept as it is)
    return next((f"{run_dir / n} {unlike[n]}" for n in names if n in unlike), None)


def _discarded(run_dir: Path) -> Path:
    """Where :func:`_discard` moves ``run_dir`` before it deletes it."""
    return run_dir.with_name(f".{run_dir.name}.discarded")


def _discard(run_dir: Path) -> None:
    """Remove the run folder ``run_dir`` (if any) as one step: renamed out of the way first
    (``.<name>.discarded`` beside it), then deleted. Deleted in place, a Ctrl-C or a kill
    midway left part of a finished run (its model without its config.json, say), which the next
    ``gatetrace run`` kept as finished and flew in the default env. A renamed folder that a
    kill left is removed by the train stage of that variant."""
    aside = _discarded(run_dir)
    shutil.rmtree(aside, ignore_errors=True)
    if not run_dir.exists():
        return
    os.replace(run_dir, aside)
    shutil.rmtree(aside, ignore_errors=True)


@contextlib.contextmanager
def _stop_if_interrupted(
    run_dir: Path, variant: str, echo: Callable[[str], None] | None
) -> Iterator[None]:
    """A training run stopped by Ctrl-C or SIGTERM (after its update, with a checkpoint but no
    model; the run raises KeyboardInterrupt, or Terminated for a SIGTERM) stops the pipeline
    too, saying where it stopped: the next variant is not trained, nor is the model it lacks
    flown. Before the training loop
    (the demonstrations, the cloning), which the run's stop request does not cover, a SIGTERM
    stops it at once (``terminated``), and is said as well."""
    from gatetrace._stop import Terminated
    from gatetrace.train.checkpoint import latest_checkpoint
    from gatetrace.train.run import extended_short_of_its_end

    try:
        yield
    except (KeyboardInterrupt, Terminated) as exc:
        word = "terminated" if isinstance(exc, Terminated) else "interrupted"
        if latest_checkpoint(run_dir) is None:  # (the demonstrations, the cloning)
            _say(echo, f"train   {variant}: {word} before its first checkpoint; the next run "
                 "of the folder starts it again")  # fmt: skip
            raise
        steps, finished = None, False
        with contextlib.suppress(OSError, ValueError, AttributeError):
            summary = json.loads((run_dir / "summary.json").read_text())
            steps = summary.get("env_steps")
            finished = (
                summary.get("interrupted") is False
                and (run_dir / "model.safetensors").is_file()
                and not extended_short_of_its_end(run_dir)  # (its model of the old end)
            )
        at = f" at {steps:,} env steps" if type(steps) is int else ""
        if finished:  # the stop found it in its last update: it wrote its model all the same
            _say(
                echo,
                f"train   {variant}: {word} in its last update{at}; the run is finished "
                "(its model is written), and the next run of the folder keeps it",
            )
        else:
            _say(
                echo,
                f"train   {variant}: {word}{at}; its checkpoint is kept, and the next run of "
                "the folder resumes it",
            )
        raise


@contextlib.contextmanager
def _holding(out: Path) -> Iterator[None]:
    """Hold an exclusive lock on the pipeline folder ``out`` while a run of it lasts: a second
    ``gatetrace run`` of the same folder at once is refused before it checks or writes anything
    there. Without it the two copied the pretrained runs through the same temporary folder
    (one removed the other's copy under way, which the other then renamed into place as a
    run), and a ``--force`` of one discarded the runs the other was training or flying. The
    lock is the system's (``flock``, :func:`gatetrace._io.exclusive_lock`), released when the
    process ends however it ends; the folder is made for it where missing and removed at the
    end if nothing went into it (a pipeline refused after the lock leaves no new folder)."""
    from gatetrace._io import exclusive_lock

    def busy(_fd: int) -> None:
        raise GatetraceError(
            f"pipeline folder {out} is in use by another gatetrace run now (one that has not "
            "ended): wait for it to end, or stop it, before running the pipeline there again"
        )

    def cannot(exc: OSError) -> GatetraceError:
        return GatetraceError(f"cannot write into {out} ({exc.strerror or exc})")

    with exclusive_lock(
        out, folder=True, busy=busy, create=True, remove=not out.exists(), cannot=cannot
    ):
        yield


def _checked_env(budget: Budget, env: Mapping[str, Any]) -> tuple[dict[str, Any], Any]:
    """The run config's env section for ``env`` and its ``EnvConfig``, checked as training will
    use them, before anything is written or solved: the fields and their types, a step that
    divides a second into whole steps (the traces' one-second delta), the city and its scene
    (start and target outside buildings, a free route between them), and the wind options'
    names and library settings."""
    from gatetrace.env.core import scene_for
    from gatetrace.trace.rollout import whole_steps_per_second
    from gatetrace.train.envs import env_config, env_section
    from gatetrace.wind.field import check_field_options

    section = env_section(budget.env_preset, **env)
    cfg = env_config(section)
    try:  # the rollout stage would refuse it, after the training
        whole_steps_per_second(cfg.dt_s)
    except GatetraceError as exc:
        raise GatetraceError(f"env dt_s {cfg.dt_s:g} s cannot be traced: {exc}") from None
    scene_for(cfg)
    if cfg.wind in ("field", "surrogate"):
        check_field_options(cfg.wind, cfg.wind_options)
    return section, cfg


def _city_notes(cfg: Any, echo: Callable[[str], None] | None) -> Any:
    """Say once the notes of a GeoJSON site of ``cfg`` (its ``EnvConfig``): what its building
    tags skipped or kept, the polygons clipped or repaired, as ``note:`` lines (``city show``,
    ``train`` and ``demo`` print the same); returns the city read (for :func:`_wind_library`),
    None for a built-in city, of which nothing is said."""
    if cfg.city in ("manhattan", "small"):
        return None
    from gatetrace.env.core import load_city

    city = load_city(cfg)
    for note in city.notes:
        _say(echo, f"note: {note}")
    return city


def _wind_library(cfg: Any, echo: Callable[[str], None] | None, city: Any = None) -> None:
    """Build the field wind's library of the training city (``cfg``: its ``EnvConfig``;
    ``city``: that city, where it has been read) first if it is missing (a new site), one line
    per direction: a training run would otherwise solve it silently for minutes."""
    from gatetrace._stop import note_of_library
    from gatetrace.commands._site import _build_parts, _library_kept
    from gatetrace.env.core import load_city
    from gatetrace.wind.field import build_field_library, library_to_build

    if cfg.wind != "field":
        return
    city = city if city is not None else load_city(cfg)
    todo = library_to_build(city, cfg.wind_options)
    if todo is None:
        return
    # (the directions a stopped build solved and kept are not solved again: it said "solving
    # the flow for 24 directions" on a resumed build as on a new one, as `train` once did)
    *_, parts, solved = _build_parts(city, cfg.wind_options)
    left = (
        f"{todo - solved} of its {todo} directions (minutes each; the other {solved} were "
        f"solved by a build that stopped, kept in {parts})"
        if solved
        else f"{todo} directions (minutes each; an interrupted build keeps its finished ones)"
    )
    _say(echo, f"wind    no field library for city {city.name!r} yet: solving the flow for "
               f"{left}")  # fmt: skip
    # (a stop in the build said "interrupted" alone: the pipeline folder, still empty, is
    # removed, so the pipeline's own note has nothing to say, though the parts are kept)
    note_of_library(_library_kept(city, cfg.wind_options))

    solved = 0  # (directions run even-first: the index just finished is no count of them)

    def done(d: int, angle: float, st: dict[str, Any]) -> None:
        nonlocal solved
        solved += 1
        _say(
            echo,
            f"wind    {solved}/{todo} directions: {angle:g}° (direction {d + 1}), "
            f"{st['steps']} steps, converged={st['converged']}, {st['wall_s']} s",
        )

    build_field_library(city, cfg.wind_options, on_direction=done,
                        say=lambda line: _say(echo, f"wind    {line}"))  # fmt: skip


def setting_text(value: Any) -> str:
    """A setting of ``pipeline.json`` as a message names it: the env overrides as JSON, as the
    record and ``--env-set`` hold them (``null``, ``true``: Python's ``None``, ``True`` read as
    other words), the budget and the seed as Python writes them (``'full'``, ``0``)."""
    return json.dumps(value, ensure_ascii=False) if isinstance(value, dict) else repr(value)


def recorded_state(out: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The settings a pipeline folder was made with (its ``pipeline.json``: budget, seed and
    any env overrides), or None where there is no record; an unreadable record is an error."""
    state = Path(out) / "pipeline.json"
    if not state.is_file():
        return None
    try:
        have = json.loads(state.read_text(encoding="utf-8"))
    except (OSError, ValueError):  # (JSONDecodeError and UnicodeDecodeError)
        have = None
    seed = have.get("seed") if isinstance(have, dict) else None
    if (
        not isinstance(have, dict)
        or not isinstance(have.get("budget"), str)
        or not isinstance(seed, int)
        or isinstance(seed, bool)
        or not isinstance(have.get("env", {}), dict)
    ):  # (every record holds both, and its env overrides as a mapping, if any)
        raise GatetraceError(f"{state} is not a gatetrace pipeline record; pass --force")
    return have


def unrecorded_products(out: str | os.PathLike[str]) -> str | None:
    """The pipeline products that the folder ``out`` holds (a ``train/<variant>/`` run, a
    trace file, an analysis, a faithfulness result, a report), named as a sentence names them
    (``train/ungated, train/constrained and 2 more``), where it holds any and has no
    ``pipeline.json``: the record of the budget and seed they were made with is lost (deleted
    by hand), so they are not known; None where it has its record, or holds none. Without the
    record, ``gatetrace run`` took the quick budget and seed 0, kept the runs of a full budget
    as finished, copied the shipped runs for the others, and so mixed the two."""
    out = Path(out)
    if not out.is_dir() or (out / "pipeline.json").exists():
        return None
    found: list[str] = []
    for sub in ("train", "traces", "analysis", "explain"):
        with contextlib.suppress(OSError):
            for entry in sorted((out / sub).iterdir()):
                if entry.name.startswith("."):  # (a temporary, a lock)
                    continue
                if entry.is_dir() and not any(entry.iterdir()):
                    continue
                found.append(f"{sub}/{entry.name}")
    if (out / "report").is_dir():
        found.append("report")
    if not found:
        return None
    return ", ".join(found[:3]) + (f" and {len(found) - 3} more" if len(found) > 3 else "")


def _state_check(
    out: Path,
    budget: Budget,
    seed: int,
    env: Mapping[str, Any],
    force: bool,
    trains: bool,
    variants: Sequence[str],
    rollout: bool = True,
) -> dict[str, Any]:
    """Refuse a pipeline folder made with another budget, seed or (where runs are trained, or
    overrides are given) env overrides, unless ``force`` redoes all of it (the train stage, and
    every variant that has products there, and the rollout stage where traces are there);
    returns the record that :func:`_record_state` writes (the overrides only when there are
    any, as before they existed)."""
    want: dict[str, Any] = {"budget": budget.name, "seed": seed}
    if env:  # as the JSON record holds them (a tuple reads back as a list)
        want["env"] = json.loads(json.dumps(dict(env), default=str))
    try:
        have = recorded_state(out)
    except GatetraceError:
        if not force:
            raise
        have = None  # (--force replaces a record it cannot read)
    if have is None:
        return want
    # the env matters where runs are trained; the later stages read it from each run
    # folder, so they need not be given it again
    keys = ("budget", "seed", "env") if env or trains else ("budget", "seed")
    unset = {"env": {}}  # a record without overrides: none were given
    pairs = [(k, have.get(k, unset.get(k)), want.get(k, unset.get(k))) for k in keys]
    diff = [f"{k} {setting_text(old)} (now {setting_text(new)})" for k, old, new in pairs
            if old != new]  # fmt: skip
    if not diff:
        return want
    if not force:
        raise GatetraceError(
            f"{out} was made with {', '.join(diff)}; use another --out, or pass --force to "
            "redo it all"
        )
    # --force redoes only the variants and stages it runs: the others' products would stay,
    # made with the old settings, under a record of the new ones
    kept = [
        v
        for v in VARIANTS
        if v not in variants
        and any(p.exists() for p in (out / "train" / v, out / "traces" / f"{v}.parquet"))
    ]
    # (and without the rollout stage, the traces flown with the old seed, which the analyze,
    # explain and report stages then used under the record of the new settings)
    flown = not rollout and any((out / "traces" / f"{v}.parquet").exists() for v in VARIANTS)
    if not trains or kept or flown:
        what = (
            f"the products of {', '.join(kept)}"
            if kept
            else "its training runs"
            if not trains
            else "its traces (run the rollout stage with it)"
        )
        raise GatetraceError(
            f"{out} was made with {', '.join(diff)}, and --force here would keep {what}; "
            "redo the whole folder (every variant, with the train stage) or use another --out"
        )
    return want


def _record_state(out: Path, record: dict[str, Any]) -> None:
    """Create the pipeline folder and write its ``pipeline.json`` (the train stage runs)."""
    from gatetrace._io import atomic_write_json

    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "pipeline.json", record)


def _check_inputs(
    out: Path, stages: Sequence[str], variants: Sequence[str], budget: Budget
) -> dict[str, tuple[Any, str, str]] | None:
    """Refuse, before anything is written, a stage whose input a stage not run now should have
    made: one sentence saying which stage to run first. Returns what
    :func:`_check_traces_of_models` read where it ran (the explain stage without the train and
    rollout stages, which would change its files), else None."""
    checked = None
    if "rollout" in stages and "train" not in stages:
        for v in variants:
            _check_model(out / "train" / v, budget)
    if "analyze" in stages and "rollout" not in stages:
        for v in variants:
            if not (out / "traces" / f"{v}.parquet").is_file():
                raise GatetraceError(
                    f"no trace file {out / 'traces' / f'{v}.parquet'}; run the rollout stage first"
                )
    if "explain" in stages:
        for v in variants:
            if "train" not in stages:
                _check_model(out / "train" / v, budget)
            if "rollout" not in stages and not (out / "traces" / f"{v}.parquet").is_file():
                raise GatetraceError(
                    f"no trace file {out / 'traces' / f'{v}.parquet'}; run the rollout stage first"
                )
        if "train" not in stages and "rollout" not in stages:
            checked = _check_traces_of_models(out, variants)
    if (
        "report" in stages
        and "rollout" not in stages
        and not any((out / "traces").glob("*.parquet"))
    ):
        raise GatetraceError(f"no trace file in {out / 'traces'}; run the rollout stage first")
    if "rollout" not in stages:
        _check_traces_unedited(out, stages, variants, checked)
    return checked


def _check_traces_unedited(
    out: Path,
    stages: Sequence[str],
    variants: Sequence[str],
    checked: Mapping[str, tuple[Any, str, str]] | None,
) -> None:
    """Refuse, where the rollout stage does not run, a variant's trace file that the analyze or
    explain stage (of ``variants``) or the report (of every variant traced) would use and whose
    data are not the ones it was recorded with (its digest, :func:`_edited`): an edited file
    was analysed and reported as the rollout's. A file without a digest (written before traces
    carried one) cannot be checked, and is used as before; the rollout stage flies it again.
    ``checked``: the traces :func:`_check_traces_of_models` read, used as they are."""
    from gatetrace.trace.schema import read_traces

    used = list(variants) if {"analyze", "explain"} & set(stages) else []
    if "report" in stages:
        used += [v for v in VARIANTS if v not in used]
    for v in used:
        trace = out / "traces" / f"{v}.parquet"
        if not trace.is_file():
            continue
        if checked and v in checked:
            tr = checked[v][0]
        else:
            try:
                tr = read_traces(trace)
            except GatetraceError:
                continue  # (the stage that reads it says why)
        if (why := _edited(tr)) is not None:
            raise GatetraceError(f"trace file {trace} {why}; run the rollout stage first")


def _check_model(run_dir: Path, budget: Budget) -> None:
    """Refuse a variant's run whose model a stage not training it would fly or measure: none
    there, or one of the end before the run was extended (``train --resume --total-steps N``)
    and stopped short of its new end, which the train stage resumes and replaces (the rollout
    stage alone flew that old model, and the train stage then trained on past it)."""
    from gatetrace.train.run import extended_short_of_its_end

    if not (run_dir / "model.safetensors").is_file():
        raise GatetraceError(_no_model(run_dir, budget))
    if extended_short_of_its_end(run_dir):
        raise GatetraceError(
            f"the run in {run_dir} was extended and stopped short of its new end; its model is "
            "of the old end, so run the train stage first (it resumes the run to its end)"
        )
    damaged = _damaged_model(run_dir)
    if damaged is not None:  # (refused now, not once the variants before it are flown)
        raise GatetraceError(
            f"{damaged}; run the train stage first (with --force where the run was trained in "
            "this folder)"
        )


def _no_model(run_dir: Path, budget: Budget) -> str:
    """Why a stage finds no model to fly or measure in ``run_dir``: no trained model, or an
    unfinished training run (a checkpoint, no model yet), which the train stage of a
    ``budget`` that trains resumes (it was "no trained model", as if nothing had been trained
    there); the quick budget's train stage refuses it unless --force, so the advice says so
    (it said that the train stage resumes it)."""
    from gatetrace.train.checkpoint import latest_checkpoint

    if (run_dir / "config.json").is_file() and latest_checkpoint(run_dir) is not None:
        unfinished = (
            f"the training run in {run_dir} is unfinished (a checkpoint, no model.safetensors yet)"
        )
        if budget.pretrained:  # (as its train stage refuses it)
            return (
                f"{unfinished}, and the {budget.name} budget trains nothing; finish it with the "
                "budget that started it, or run the train stage with --force to replace it "
                "with the pretrained run"
            )
        return f"{unfinished}; run the train stage first, which resumes it"
    return f"no trained model in {run_dir}; run the train stage first"


def _check_traces_of_models(out: Path, variants: Sequence[str]) -> dict[str, tuple[Any, str, str]]:
    """Refuse, before the explain stage measures any variant, a trace file whose metadata names
    another model than its variant's ``model.safetensors`` (trained again after the rollout):
    the faithfulness check replays a trace through the policy that recorded it. Returns, per
    variant, the traces, the trace file's SHA-256 (of the bytes they were read from) and the
    model file's, which the stage uses as they are (each file read and hashed once here)."""
    from gatetrace._io import sha256_file
    from gatetrace.trace.schema import read_traces_sha256

    checked = {}
    for v in variants:
        trace, model = out / "traces" / f"{v}.parquet", out / "train" / v / "model.safetensors"
        tr, trace_sha = read_traces_sha256(trace)
        model_sha = sha256_file(model)
        recorded_by = tr.meta.model_sha256
        if recorded_by is not None and recorded_by != model_sha:
            raise GatetraceError(
                f"{trace} was recorded by another model than {model} (trained again after the "
                "rollout); run the rollout stage first"
            )
        checked[v] = (tr, trace_sha, model_sha)
    return checked


def _check_products(out: Path, stages: Sequence[str], variants: Sequence[str]) -> None:
    """Refuse, before any stage runs, a product's path that is in the way: a folder where a
    trace file goes, a file where an analysis folder goes, a traces or analysis folder that
    takes no new file (read-only, another user's), an explain folder that
    ``gatetrace explain`` would not replace (a file, or other files than an earlier result) and
    a report folder that is a file or holds more than an earlier report (the stages before it
    would run first), and a file or a link where the swap of an explain or report folder moves
    the earlier one aside (:func:`gatetrace._io.check_swap_aside`)."""
    from gatetrace._io import check_swap_aside, check_writable_dir
    from gatetrace.explain.run import is_replaceable_results_dir
    from gatetrace.report.report import REPORT_ENTRIES, _is_report_dir

    for v in variants:
        trace, dest = out / "traces" / f"{v}.parquet", out / "analysis" / v
        if "rollout" in stages and trace.is_dir():
            raise GatetraceError(f"{trace} is a folder, where the pipeline writes a trace file")
        if ("analyze" in stages or "report" in stages) and dest.exists() and not dest.is_dir():
            raise GatetraceError(f"{dest} is a file, where the pipeline keeps a folder")
        # (a folder that takes no new file, another user's or read-only: refused now, where the
        # stage flew its trajectories or made its analysis first and failed at the write)
        if "rollout" in stages:
            check_writable_dir(trace.parent)
        if "analyze" in stages:
            check_writable_dir(dest)
        ex = out / "explain" / v
        if "explain" in stages and not is_replaceable_results_dir(ex):
            if not ex.is_dir():
                kind = "is a file"
            elif not (ex / "explain.json").is_file():
                kind = "holds no earlier explain result"
            else:
                kind = "holds other files beside an earlier explain result"
            raise GatetraceError(
                f"{ex} {kind}, where the pipeline keeps its faithfulness results; move it away"
            )
        if "explain" in stages:
            check_writable_dir(ex)  # (a file in the way above it)
            check_swap_aside(ex)  # (its swap refused it after the stages before it)
    report = out / "report"
    if "report" in stages and report.exists() and not _is_report_dir(report):
        if not report.is_dir():
            kind = "is a file"
        elif {e.name for e in report.iterdir()} <= REPORT_ENTRIES:  # (a report.md of one's own)
            kind = "is not an earlier report"
        else:
            kind = "holds more than an earlier report"
        raise GatetraceError(
            f"{report} {kind} (report.html, report.md, figures/); the pipeline replaces only "
            "an earlier report there, so move it away"
        )
    if "report" in stages:
        check_swap_aside(report)


#: What a training run writes in its folder (and the shipped pretrained runs hold): the only
#: entries of a ``train/<variant>/`` folder that the pipeline removes with it.
RUN_ENTRIES: tuple[str, ...] = (
    "config.json", "metrics.csv", "summary.json", "model.safetensors", "model.onnx",
    "demos.npz", "checkpoints", "tb",
)  # fmt: skip
_RUN_TEMPORARY = re.compile(
    r"\.(?:" + "|".join(re.escape(n) for n in RUN_ENTRIES) + r")\.[a-z0-9_]{8}\.tmp"
)  # (a killed writer's, gatetrace._io.atomic_path's naming)


def _not_a_runs(run_dir: Path) -> list[str]:
    """The entries of the folder ``run_dir`` that no training run writes, sorted."""
    try:
        names = [e.name for e in run_dir.iterdir()]
    except OSError:
        return []
    return sorted(n for n in names if n not in RUN_ENTRIES and not _RUN_TEMPORARY.fullmatch(n))


def _check_run_folders(out: Path, budget: Budget, variants: Sequence[str], force: bool) -> None:
    """Refuse, before anything is written, a ``train/<variant>/`` folder that the train stage
    would remove (with ``force``; else where it holds no finished run and no run to resume, to
    copy the pretrained run in or to start the run again) and that holds entries no training
    run writes: a user's own files there were deleted with it without a word."""
    from gatetrace.train.checkpoint import latest_checkpoint
    from gatetrace.train.run import extended_short_of_its_end

    for v in variants:
        run_dir = out / "train" / v
        if not run_dir.is_dir():
            continue
        started = (run_dir / "config.json").is_file()
        extended = extended_short_of_its_end(run_dir)
        damaged = None if force or extended else _damaged_model(run_dir)
        if damaged is None and budget.pretrained and not (force or extended):
            damaged = _unlike_pretrained(run_dir, v)  # (copied again, so not kept)
        if damaged is not None and not budget.pretrained:
            # (a training run is never discarded unasked; the quick budget copies it again)
            raise GatetraceError(
                f"{damaged}; pass --force to train the run in {run_dir} again (or move it away)"
            )
        kept = damaged is None and (
            (run_dir / "model.safetensors").is_file()
            or (started and (budget.pretrained or latest_checkpoint(run_dir) is not None))
        )  # (finished; refused as unfinished, or resumed)
        if kept and not force:
            continue
        foreign = _not_a_runs(run_dir)
        if foreign:
            new = "the pretrained run" if budget.pretrained else "a new run"
            shown = ", ".join(foreign[:3]) + (
                f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
            )
            raise GatetraceError(
                f"{run_dir} holds {shown}, which no training run writes; the train stage "
                f"would replace the folder with {new} and so delete them: move them out of it "
                "(or use another --out)"
            )


def _check_run_variants(
    out: Path, stages: Sequence[str], variants: Sequence[str], force: bool
) -> None:
    """Refuse, before anything is written, a ``train/<variant>/`` folder that the stages run now
    would keep, resume or fly and whose run is of another gate variant (its model file's
    policy, else its config.json's): a run copied into the wrong folder was flown, analysed and
    reported as the folder's variant. Read from the model file's header alone (the stages load
    and check it in full); a folder the train stage discards (``force``) is not looked at."""
    from gatetrace.train.checkpoint import peek_file

    if not {"train", "rollout", "explain"} & set(stages) or ("train" in stages and force):
        return
    for v in variants:
        run_dir = out / "train" / v
        model, config = run_dir / "model.safetensors", run_dir / "config.json"
        found, source = None, None
        if model.is_file():
            peeked = peek_file(model)
            policy = peeked[1].get("policy") if peeked is not None else None
            found, source = (policy or {}).get("variant"), model.name
        elif "train" in stages and config.is_file():  # (resumed)
            with contextlib.suppress(OSError, ValueError, AttributeError, KeyError, TypeError):
                found = json.loads(config.read_text(encoding="utf-8"))["policy"].get("variant")
                source = config.name
        if isinstance(found, str) and found != v:
            redo = " (or pass --force to train it again)" if "train" in stages else ""
            raise GatetraceError(
                f"{run_dir} holds a run of the {found} variant (its {source}), where the "
                f"pipeline keeps its {v} run: move it to train/{found} or away{redo}"
            )


def _explained(
    shown: Callable[[int, int, str], None] | None,
) -> Callable[[str, int, int], None] | None:
    """The explain stage's ``progress(stage, done, total)`` drawn on a :func:`step_bar`'s
    ``shown(done, total, what)`` (the stage under way named beside it); None without a bar."""
    if shown is None:
        return None
    return lambda stage, done, total: shown(done, total, stage)


def _trace_not_of(trace: Path, model: Path, rollout: Any) -> str | None:
    """None where the trace file was recorded from this model file (its SHA-256 in the
    metadata) with these rollout settings (a ``RolloutConfig``; a file made by hand with others
    is not the pipeline's), else why not, in words: the rollout stage says it before flying
    again (it said only that it flew)."""
    from gatetrace._io import sha256_file
    from gatetrace.trace.schema import read_traces

    try:
        tr = read_traces(trace)
    except GatetraceError:
        return "is not readable"
    meta = tr.meta
    settings = json.loads(json.dumps(rollout.to_dict(), default=str))  # (as the rollout stores)
    if meta.config.get("rollout") != settings:
        return "was recorded with other rollout settings"
    if not model.is_file() or meta.model_sha256 != sha256_file(model):
        return "was recorded by another model file than the run's"
    # (its data changed after the rollout, its metadata kept: it was kept as the recorded one,
    # and the analysis and report described other data than the rollout's)
    if meta.data_sha256 is None:
        return (
            "carries no digest of its data (written by an earlier gatetrace version), so its "
            "data cannot be checked"
        )
    return _edited(tr)


def _edited(tr: Any) -> str | None:
    """Why the data of the traces ``tr``, read from a file, are not those it was written with
    (the digest its metadata holds, ``data_sha256``: changed after it was written, its metadata
    kept); None where they are, and where the file holds no digest (written before traces
    carried one)."""
    from gatetrace.trace.schema import traces_data_sha256

    stored = tr.meta.data_sha256
    if stored is None or traces_data_sha256(tr) == stored:
        return None
    return (
        "holds other data than it was recorded with (changed after the rollout, its metadata "
        "kept: the digest of its data in the metadata does not match)"
    )


#: The folders of a pipeline folder that its stages write.
STAGE_FOLDERS: tuple[str, ...] = ("train", "traces", "analysis", "explain", "report")


#: A file that marks a folder as another command's product, which ``gatetrace run`` refuses as
#: its pipeline folder, and what the folder is then.
_OTHER_PRODUCTS: tuple[tuple[str, str], ...] = (
    ("config.json", "a training run"),
    ("analysis.json", "an analysis"),
    ("explain.json", "a faithfulness result"),
    ("report.html", "a report"),
)


def check_pipeline_folder(out: str | os.PathLike[str]) -> None:
    """Refuse as a pipeline folder ``out`` a folder that is another command's product: a
    training run, an analysis, a faithfulness result or a report (by the file that marks it),
    or one of a pipeline folder's own folders (``train``, ``traces``, ``analysis``,
    ``explain``, ``report`` beside a ``pipeline.json``). The pipeline wrote its
    ``pipeline.json`` and its folders in among that product's files, and the pipeline folder
    around it then refused its own product (``…/report holds more than an earlier report``)."""
    out = Path(out)
    if not out.is_dir():
        return
    for name, what in _OTHER_PRODUCTS:
        if (out / name).is_file():  # (the pipeline's products went in beside it)
            raise GatetraceError(
                f"{out} holds {what} (its {name}), not a pipeline folder, which keeps its runs "
                "in train/<variant>/; give --out a folder of its own"
            )
    parent = out.resolve().parent
    if out.resolve().name in STAGE_FOLDERS and (parent / "pipeline.json").is_file():
        raise GatetraceError(
            f"{out} is the {out.resolve().name} folder of the pipeline folder {parent} (its "
            "pipeline.json), not a pipeline folder of its own; give --out a folder of its own"
        )


def _earlier_not_of(
    marker: Path,
    shas: Mapping[str, str],
    what: str,
    damaged: Callable[[Path], str | None],
) -> str | None:
    """Why the earlier result whose marker is ``marker`` (``analysis.json``, ``explain.json``),
    not kept, is made again, in words: a file beside it deleted or changed by hand (what
    ``damaged`` of its folder says), not readable, of another file than ``shas``
    (``trace_sha256``, ``model_sha256``: the SHA-256 of the files it is of now; ``what`` names
    them) or of other settings or definitions; None where there is no earlier result. The
    stage said only that it made it, as if none had been there (the rollout stage says why it
    flies again). A folder of files without its marker is incomplete."""
    if (why := damaged(marker.parent)) is not None:
        return f"the earlier results are incomplete ({why})"
    if not marker.is_file():
        with contextlib.suppress(OSError):
            if any(marker.parent.iterdir()):
                return f"the earlier results are incomplete ({marker.name} is missing)"
        return None
    try:
        meta = json.loads(marker.read_text(encoding="utf-8"))["meta"]
        recorded = {k: meta.get(k) for k in shas}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return f"the earlier results are not readable ({marker.name})"
    if recorded != dict(shas):
        return f"the earlier results are of another {what}"
    return "the earlier results were made with other settings or definitions"


def checked_stages(
    stages: Sequence[str] | str | None, variants: Sequence[str] | str
) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The stages (all where None) and variants of a pipeline run as tuples, a variant named
    twice once; a name that is none of them is one :class:`GatetraceError`."""
    if isinstance(stages, str):  # (one stage, not the stages 'r', 'e', 'p', …)
        stages = (stages,)
    if isinstance(variants, str):
        variants = (variants,)
    stages = tuple(STAGES if stages is None else stages)
    bad = [s for s in stages if s not in STAGES]
    if bad or not stages:
        raise GatetraceError(f"stages must be among {', '.join(STAGES)}, got {list(stages)}")
    bad = [v for v in variants if v not in VARIANTS]
    if bad or not variants:
        raise GatetraceError(f"variants must be among {', '.join(VARIANTS)}, got {list(variants)}")
    return stages, tuple(dict.fromkeys(variants))


def run_pipeline(
    out: str | os.PathLike[str],
    budget: str | Budget = "quick",
    *,
    stages: Sequence[str] | None = None,
    variants: Sequence[str] = VARIANTS,
    seed: int = 0,
    threads: int | None = None,
    force: bool = False,
    progress: bool = True,
    echo: Callable[[str], None] | None = None,
    env_overrides: Mapping[str, Any] | None = None,
) -> Path:
    """Run ``stages`` (None: all) of the pipeline for ``variants`` into ``out``; returns the
    report path (or ``out`` when the report stage is not among ``stages``). A single stage or
    variant may be given as its name alone.

    A product that exists and still matches its input is kept (traces: recorded from the
    run's model file, their data those recorded, by their digest; analysis: of the trace
    file), unless its stage is named in ``stages`` or ``force`` is set; training runs are
    never discarded unless ``force``. ``threads``: torch
    and numba threads of the training (None: 1 for a new run; a resumed run keeps its own, as
    the same thread count makes the same updates). A folder made with
    another budget, seed or ``env_overrides`` (EnvConfig fields for the runs trained here) is
    refused unless ``force``.
    """
    from gatetrace._io import check_writable_dir, sha256_file
    from gatetrace._progress import flight_bar, step_bar
    from gatetrace._threads import set_compute_threads
    from gatetrace.analysis import analyze_file
    from gatetrace.analysis.protocol import AnalysisConfig, damaged_results, results_are_of
    from gatetrace.report import write_report
    from gatetrace.trace.rollout import RolloutConfig, record_traces, run_env_config
    from gatetrace.train.envs import env_config, env_section, make_vector_env

    if isinstance(budget, str):
        if budget not in BUDGETS:
            raise GatetraceError(f"budget must be one of {', '.join(BUDGETS)}, got {budget!r}")
        budget = BUDGETS[budget]
    named = stages is not None
    stages, variants = checked_stages(stages, variants)
    if threads is not None and (
        not isinstance(threads, int) or isinstance(threads, bool) or not 1 <= threads <= 1024
    ):  # (as training refuses it, after the folder was made)
        raise GatetraceError(f"threads must be a whole number in [1, 1024], got {threads!r}")
    if threads is not None and budget.pretrained:  # (it would be ignored without a word)
        raise GatetraceError(
            f"the {budget.name} budget trains nothing (it copies the shipped pretrained runs), so "
            "--threads, the training's thread count, does not apply; leave it out"
        )
    if threads is not None and "train" not in stages:  # (ignored without a word as well)
        raise GatetraceError(
            "--threads is the training's thread count, and the train stage is not run (the "
            "rollout and explain stages fly on one thread); leave it out"
        )
    # the rollout's seed rules and the env overrides, before anything is written
    RolloutConfig(trajectories=budget.trajectories, seed=seed)
    env = dict(env_overrides or {})
    if env and budget.pretrained:
        raise GatetraceError(
            f"the {budget.name} budget flies the shipped pretrained runs, trained on the built-in "
            "city, so it takes no env settings; use a budget that trains (full or paper)"
        )
    if env:  # checked before anything is written or solved
        section, env_cfg = _checked_env(budget, env)
    else:
        section = env_section(budget.env_preset)
        env_cfg = env_config(section)
    out = Path(out)
    if out.is_symlink() and not out.exists():  # (the lock could not make it: "File exists")
        raise GatetraceError(
            f"pipeline folder {out} is a link to {os.readlink(out)}, which does not exist; "
            "make that folder first, or give --out another folder"
        )
    if out.exists() and not out.is_dir():
        raise GatetraceError(f"pipeline folder {out} is a file")
    check_pipeline_folder(out)
    check_writable_dir(out)
    if not out.exists() and "train" not in stages:
        raise GatetraceError(f"pipeline folder {out} does not exist; run the train stage first")
    with _holding(out):  # (the rest within the folder's lock: a second run of it is refused)
        for sub in ("train", "traces", "analysis", *(f"train/{v}" for v in variants)):
            if (out / sub).exists() and not (out / sub).is_dir():
                raise GatetraceError(f"{out / sub} is a file, where the pipeline keeps a folder")
        trains = "train" in stages
        record = _state_check(out, budget, seed, env, force, trains, variants,
                              rollout="rollout" in stages)  # fmt: skip
        checked = _check_inputs(out, stages, variants, budget)
        _check_products(out, stages, variants)
        if trains:
            _check_run_folders(out, budget, variants, force)
        _check_run_variants(out, stages, variants, force)
        if "rollout" in stages and not (trains and force):  # (--force trains them again first)
            # a kept run's model trained in another env than its config.json names is refused now,
            # not once the variants before it have been trained and flown
            for v in variants:
                if (out / "train" / v / "model.safetensors").is_file() and not (
                    trains
                    and (
                        _damaged_model(out / "train" / v)
                        or (budget.pretrained and _unlike_pretrained(out / "train" / v, v))
                    )  # (copied again first)
                ):
                    run_env_config(out / "train" / v)
        # (a site of one's own: how its file was read, as train and city show say it)
        site = _city_notes(env_cfg, echo) if env else None
        if (
            trains
            and not budget.pretrained
            and any(
                force or not (out / "train" / v / "model.safetensors").is_file() for v in variants
            )
        ):
            # the wind library goes to the cache, so it is built before anything is written in
            # the folder; then one drone's env checks what only a built env can (the wind
            # model's own options)
            _wind_library(env_cfg, echo, site)
            if env:
                make_vector_env(section, 1).close()
        if trains:
            _record_state(out, record)
        redo = force or named

        if trains:
            if force:  # all first: a --force stopped in its first training leaves no earlier run
                for v in variants:  # that a later run would keep as finished
                    _discard(out / "train" / v)
            for v in variants:
                _train(out, budget, v, seed, threads, progress, echo, env)

        if {"rollout", "explain"} & set(stages):
            # the policy is flown and replayed on one thread, as gatetrace rollout and gatetrace
            # explain do by default: torch's sums differ in their last digits with the thread
            # count (the traces' values and action probabilities did), which was the machine's
            # core count, or the training's --threads
            set_compute_threads(1)

        if "rollout" in stages:
            for v in variants:
                run_dir, trace = out / "train" / v, out / "traces" / f"{v}.parquet"
                cfg = RolloutConfig(trajectories=budget.trajectories, seed=seed)
                model = run_dir / "model.safetensors"
                why = _trace_not_of(trace, model, cfg) if trace.is_file() and not redo else None
                if trace.is_file() and not redo and why is None:
                    _say(echo, f"rollout {v}: traces kept ({trace})")
                    continue
                if not model.is_file():
                    raise GatetraceError(_no_model(run_dir, budget))
                if why is not None:
                    _say(echo, f"rollout {v}: the earlier trace file {why}; flying again")
                _say(echo, f"rollout {v}: {budget.trajectories} trajectories → {trace}")
                # (the bar as gatetrace rollout draws it, labelled with the variant flown)
                with flight_bar(progress, budget.trajectories, f"rollout {v}") as flown:
                    record_traces(run_dir, trace, cfg, progress=flown)

        if "analyze" in stages:
            for v in variants:
                trace, dest = out / "traces" / f"{v}.parquet", out / "analysis" / v
                if not trace.is_file():
                    raise GatetraceError(f"no trace file {trace}; run the rollout stage first")
                sha = sha256_file(trace)
                # (of the settings it analyses with: one made by hand with others is not its own)
                if not redo and results_are_of(dest, sha, AnalysisConfig()):
                    _say(echo, f"analyze {v}: results kept ({dest})")
                    continue
                if not redo and (
                    why := _earlier_not_of(
                        dest / "analysis.json", {"trace_sha256": sha}, "trace file",
                        damaged_results,
                    )
                ):  # fmt: skip
                    _say(echo, f"analyze {v}: {why}; analysing again")
                _say(echo, f"analyze {v}: → {dest}")
                analyze_file(trace, dest)

        if "explain" in stages:
            from gatetrace.explain import (
                ExplainConfig,
                explain_run,
                explanation_is_of,
                write_explanation,
            )
            from gatetrace.explain.run import damaged_explanation

            for v in variants:
                run_dir, trace = out / "train" / v, out / "traces" / f"{v}.parquet"
                if not trace.is_file():
                    raise GatetraceError(f"no trace file {trace}; run the rollout stage first")
                if not (run_dir / "model.safetensors").is_file():
                    raise GatetraceError(_no_model(run_dir, budget))
            # (every variant's, before any is measured; the files' digests, used as they are: a
            # result redone hashes neither file again but the model after its policy is loaded)
            checked = checked or _check_traces_of_models(out, variants)
            for v in variants:
                run_dir, trace = out / "train" / v, out / "traces" / f"{v}.parquet"
                dest = out / "explain" / v
                tr, trace_sha, model_sha = checked[v]
                cfg = ExplainConfig()
                if not redo and explanation_is_of(dest, trace_sha, model_sha, cfg):
                    _say(echo, f"explain {v}: results kept ({dest})")
                    continue
                if not redo and (
                    why := _earlier_not_of(
                        dest / "explain.json",
                        {"trace_sha256": trace_sha, "model_sha256": model_sha},
                        "trace or model file",
                        damaged_explanation,
                    )
                ):
                    _say(echo, f"explain {v}: {why}; measuring again")
                _say(echo, f"explain {v}: group ablation and integrated gradients → {dest}")
                with step_bar(progress, f"explain {v}") as shown:
                    ex = explain_run(run_dir, trace, cfg, model_sha256=model_sha,
                                     read=(tr, trace_sha), progress=_explained(shown))  # fmt: skip
                write_explanation(ex, dest)

        if "report" in stages:
            # (the folder's one report covers every variant traced there, as gatetrace report
            # of the folder does: said where the run was asked for fewer, which it is not of)
            traced = sorted(p.stem for p in (out / "traces").glob("*.parquet"))
            # (a trace file of no variant's, put there by hand, is reported too: said as such;
            # it was said as if the run were of fewer variants: "not of ungated and constrained
            # and unconstrained alone")
            fewer = any(t in VARIANTS and t not in variants for t in traced)
            foreign = [t for t in traced if t not in VARIANTS]
            if fewer or foreign:
                alone = f", not of {' and '.join(variants)} alone" if fewer else ""
                theirs = (
                    f"; {', '.join(f'{t}.parquet' for t in foreign)} "
                    f"{'is' if len(foreign) == 1 else 'are'} no variant's of the pipeline "
                    "(not flown by it)"
                    if foreign
                    else ""
                )
                _say(
                    echo,
                    f"report: writing HTML and Markdown of every variant traced in "
                    f"{out / 'traces'} ({', '.join(traced)}){alone}{theirs}",
                )
            else:
                _say(echo, "report: writing HTML and Markdown")
            with step_bar(progress, "report") as shown:
                # (the settings it analyses with)
                path = write_report(out, config=AnalysisConfig(), progress=shown)
            _say(echo, f"report: {path}")
            return path
        return out
