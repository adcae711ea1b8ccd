"""Top-level commands of the train stage (thin wrappers over :mod:`gatetrace.train`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from gatetrace.errors import GatetraceError, counted

__all__ = ["assignments", "register"]

# Options of both commands here (train, record-demos): the env the episodes are flown in.
EnvPresetOpt = Annotated[
    str, typer.Option("--env-preset", help="Env preset: default (paper scene) or small.")
]
EnvSetOpt = Annotated[
    list[str] | None,
    typer.Option("--env-set", help="Override an EnvConfig field, FIELD=JSON (repeatable)."),
]
ProgressOpt = Annotated[bool, typer.Option(help="Show a progress bar on stderr.")]


def train(
    ctx: typer.Context,
    out: Annotated[Path | None, typer.Option("--out", help="Run folder to create.")] = None,
    variant: Annotated[
        str, typer.Option(help="Gate variant: unconstrained, constrained or ungated.")
    ] = "unconstrained",
    preset: Annotated[str, typer.Option(help="Network and PPO preset: cpu or paper.")] = "cpu",
    recipe: Annotated[
        str | None,
        typer.Option(
            help="Named option set: cloning, sharp or preference (explicit options override it)."
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of init, sampling, minibatches, env resets.")] = 0,
    total_steps: Annotated[
        int | None,
        typer.Option(
            "--total-steps", help="Environment steps (default: preset's); on --resume a new end."
        ),
    ] = None,
    env_preset: EnvPresetOpt = "default",
    env_set: EnvSetOpt = None,
    ppo_set: Annotated[
        list[str] | None,
        typer.Option("--ppo-set", help="Override a PPO setting, FIELD=JSON (repeatable)."),
    ] = None,
    policy_set: Annotated[
        list[str] | None,
        typer.Option("--policy-set", help="Override a policy setting, FIELD=JSON (repeatable)."),
    ] = None,
    stop_at_rolling: Annotated[
        float | None,
        typer.Option(
            "--stop-at-rolling",
            help="Stop once the success rate of the last --rolling-window episodes (with "
            "--curriculum, of those begun at reach 1) reaches this.",
        ),
    ] = None,
    rolling_window: Annotated[
        int | None,
        typer.Option(
            "--rolling-window",
            help="Episodes of the rolling success rate, its 95 % convergence episode, "
            "--stop-at-rolling and the curriculum (100).",
        ),
    ] = None,
    eval_episodes: Annotated[
        int | None,
        typer.Option("--eval-episodes", help="Greedy evaluation episodes at every metrics row."),
    ] = None,
    stop_at_eval: Annotated[
        float | None,
        typer.Option("--stop-at-eval", help="Stop once the greedy success rate reaches this."),
    ] = None,
    summary_freq: Annotated[
        int | None, typer.Option("--summary-freq", help="Env steps between metric rows.")
    ] = None,
    checkpoint_interval: Annotated[
        int | None, typer.Option("--checkpoint-interval", help="Env steps between checkpoints.")
    ] = None,
    threads: Annotated[
        int | None,
        typer.Option(help="torch and numba threads (default 1; on --resume the run's own)."),
    ] = None,
    device: Annotated[
        str | None,
        typer.Option(help="cpu (default), cuda, cuda:N or auto; on --resume it overrides."),
    ] = None,
    curriculum: Annotated[
        bool,
        typer.Option(help="Start curriculum: begin near the target, move back along the route."),
    ] = False,
    curriculum_start: Annotated[
        float | None,
        typer.Option(
            "--curriculum-start", help="With --curriculum: the first reach, in (0, 1] (0.1)."
        ),
    ] = None,
    curriculum_step: Annotated[
        float | None,
        typer.Option(
            "--curriculum-step",
            help="With --curriculum: reach added at a level-up, in (0, 1] (0.1).",
        ),
    ] = None,
    curriculum_threshold: Annotated[
        float | None,
        typer.Option(
            "--curriculum-threshold",
            help="With --curriculum: rolling success at a reach that moves it on, in [0, 1] (0.8).",
        ),
    ] = None,
    precision: Annotated[
        str,
        typer.Option(help="float32, or bfloat16 matrix products (CPUs with AMX / AVX-512 BF16)."),
    ] = "float32",
    demos: Annotated[
        str | None,
        typer.Option(
            help="Behavioural cloning from 'scripted' (the scripted pilot) or a demos .npz file."
        ),
    ] = None,
    demo_episodes: Annotated[
        int | None,
        typer.Option("--demo-episodes", help="Scripted-pilot episodes for --demos scripted."),
    ] = None,
    demo_preference_aware: Annotated[
        bool | None,
        typer.Option(
            "--demo-preference-aware/--no-demo-preference-aware",
            help="The scripted pilot plans each route for the episode's preference (time "
            "against coverage).",
        ),
    ] = None,
    bc_strength: Annotated[
        float | None, typer.Option("--bc-strength", help="Weight of the cloning loss.")
    ] = None,
    bc_steps: Annotated[
        int | None,
        typer.Option("--bc-steps", help="Env steps over which the cloning weight decays to 0."),
    ] = None,
    bc_pretrain_steps: Annotated[
        int | None,
        typer.Option("--bc-pretrain-steps", help="Cloning-only gradient steps before PPO starts."),
    ] = None,
    bc_pretrain_decay: Annotated[
        bool | None,
        typer.Option(
            "--bc-pretrain-decay/--no-bc-pretrain-decay",
            help="Cosine decay of the learning rate over the cloning-only steps.",
        ),
    ] = None,
    bc_pretrain_lr: Annotated[
        float | None,
        typer.Option("--bc-pretrain-lr", help="Learning rate of the pretraining (default: PPO's)."),
    ] = None,
    bc_sharpen: Annotated[
        float | None,
        typer.Option("--bc-sharpen", help="Factor on the action logits after the pretraining."),
    ] = None,
    bc_relabel: Annotated[
        bool | None,
        typer.Option(
            "--bc-relabel/--no-bc-relabel",
            help="Clone the pretrained policy's own most likely actions during PPO.",
        ),
    ] = None,
    resume: Annotated[
        Path | None, typer.Option("--resume", help="Continue the run in this folder.")
    ] = None,
    progress: ProgressOpt = True,
) -> None:
    """Train a group-gated recurrent PPO drone policy (writes RUN_DIR, see docs/training.md)."""
    from gatetrace._progress import progress_shown
    from gatetrace._stop import resume_note
    from gatetrace.commands._site import say_city_notes, say_if_library_builds
    from gatetrace.train.run import resume_run, start_run

    run = resume if resume is not None else out
    # Ctrl-C or SIGTERM: the run stops after its update and writes a checkpoint (at a second
    # one it keeps its newest); the exit status is 130 or 143 (as every command's), not a
    # finished run's 0, and the CLI's line says how to resume it (_stop_note)
    with resume_note(lambda: _stop_note(run)):
        if resume is not None:
            _refuse_run_settings_on_resume(ctx)
            # (both read "has no checkpoint to resume from", as if the run were there)
            if not resume.exists():
                raise GatetraceError(f"run folder {resume} does not exist")
            if not resume.is_dir():
                raise GatetraceError(f"--resume names a run folder; {resume} is a file")
            if (resume / "pipeline.json").is_file() and not (resume / "config.json").exists():
                # (it read "has no checkpoint to resume from", as if the runs were lost)
                raise GatetraceError(
                    f"{resume} is a pipeline folder (its pipeline.json), whose runs are in "
                    f"{resume / 'train'}/<variant>/: resume one of them with --resume, or the "
                    f"whole pipeline with gatetrace run --out {resume}"
                )
            say_city_notes(_stored_env(resume))
            shown = progress_shown(progress)
            summary = resume_run(
                resume, progress=shown, threads=threads, device=device, total_steps=total_steps
            )
        else:
            if out is None:
                raise GatetraceError("train needs --out RUN_DIR (or --resume RUN_DIR)")
            _refuse_files_a_run_writes(out)
            if not (out / "config.json").exists():  # (else the refusal of a run there comes)
                # before the demonstrations and the env (minutes of solving, on a new site)
                if (cfg := _env_config(env_preset, env_set)) is not None:
                    say_if_library_builds(cfg, say_city_notes(cfg))
            summary = start_run(
                out,
                recipe=recipe,
                variant=variant,
                preset=preset,
                seed=seed,
                total_steps=total_steps,
                env_preset=env_preset,
                env_overrides=assignments("--env-set", env_set),
                ppo_overrides=assignments("--ppo-set", ppo_set),
                policy_overrides=assignments("--policy-set", policy_set),
                stop_at_rolling=stop_at_rolling,
                rolling_window=rolling_window,
                eval_episodes=eval_episodes,
                stop_at_eval=stop_at_eval,
                summary_freq=summary_freq,
                checkpoint_interval=checkpoint_interval,
                threads=1 if threads is None else threads,
                precision=precision,
                curriculum=curriculum,
                curriculum_start=curriculum_start,
                curriculum_step=curriculum_step,
                curriculum_threshold=curriculum_threshold,
                demos=demos,
                demo_episodes=demo_episodes,
                demo_preference_aware=demo_preference_aware,
                bc_strength=bc_strength,
                bc_steps=bc_steps,
                bc_pretrain_steps=bc_pretrain_steps,
                bc_pretrain_decay=bc_pretrain_decay,
                bc_pretrain_lr=bc_pretrain_lr,
                bc_sharpen=bc_sharpen,
                bc_relabel=bc_relabel,
                device=device,
                progress=progress_shown(progress),
            )
    typer.echo(json.dumps(summary, indent=2, default=str))


def _env_config(preset: str, env_set: list[str] | None):
    """The ``EnvConfig`` the options name, or None where they make none (the run's own error
    says why): what is said before the run of its site and wind library is said of it."""
    from gatetrace.env import env_preset as make_env_config

    try:
        return make_env_config(preset, **assignments("--env-set", env_set))
    except GatetraceError:
        return None


def _stored_env(run: Path):
    """The ``EnvConfig`` in a run folder's config.json, or None where it has none that reads
    (the resume's own error says why)."""
    from gatetrace.env.config import EnvConfig

    try:
        return EnvConfig.from_dict(json.loads((run / "config.json").read_text("utf-8"))["env"])
    except (OSError, ValueError, KeyError, TypeError, GatetraceError):
        return None


#: Files a run writes into its folder that may be there without a run (whose config.json is
#: written first): another tool's summary or metrics, a model copied there.
_RUN_FILES = ("summary.json", "metrics.csv", "model.safetensors", "model.onnx", "demos.npz")


def _refuse_files_a_run_writes(out: Path) -> None:
    """Refuse an ``--out`` folder that holds no run but files of a run's names, which the new
    run replaced without a word (a folder with a run is ``start_run``'s error)."""
    if not out.is_dir() or (out / "config.json").exists():
        return
    if (out / "pipeline.json").is_file():  # (the run's files went in beside the pipeline's)
        raise GatetraceError(
            f"{out} is a pipeline folder (its pipeline.json), whose runs are in "
            f"{out / 'train'}/<variant>/; give --out a folder of its own"
        )
    if any((out / "checkpoints").glob("ckpt_*.safetensors")):
        # (the new run's went in beside them, and --resume took the newest: another run's)
        raise GatetraceError(
            f"{out} holds a run's checkpoints ({out / 'checkpoints'}/ckpt_*.safetensors) but no "
            "config.json: a new run would write its own beside them and --resume would take "
            "the newest of all; give --out a new or empty folder"
        )
    taken = [name for name in _RUN_FILES if (out / name).exists()]
    if taken:
        raise GatetraceError(
            f"{out} holds {', '.join(taken)} but no run (no config.json); the run would replace "
            f"{'it' if len(taken) == 1 else 'them'}: give --out a new or empty folder"
        )
    if (out / "tb").is_dir() and any((out / "tb").iterdir()):
        # (the run's events went in among them: TensorBoard showed the two as one run)
        raise GatetraceError(
            f"{out} holds TensorBoard logs ({out / 'tb'}) but no run (no config.json); the run "
            "would write its own among them: give --out a new or empty folder"
        )


def _stop_note(run: Path | None) -> str | None:
    """What the CLI says after ``interrupted:`` of a run stopped in ``run``: a run stopped in its
    last update has finished all the same (its model is written); one with its ``config.json``
    is continued by ``--resume`` (from its newest checkpoint, else from the start)."""
    steps = _finished_steps(run)
    if steps is not None:
        return (
            f"the run had done all its {steps:,} steps when it was stopped; its model and "
            f"summary are written in {run}"
        )
    if run is not None and (run / "config.json").is_file():
        return f"continue the run with gatetrace train --resume {run}"
    return None


def _finished_steps(run: Path | None) -> int | None:
    """The env steps of the finished run in ``run`` (its model written, its summary not marked
    interrupted, and at the end its config.json sets or stopped early), or None. A finished run
    extended (``--resume --total-steps N``) and stopped before its loop keeps the model and
    summary of its old end, while its config.json holds the new one, which ``--resume`` trains
    on to: it is no finished run."""
    if run is None or not (run / "model.safetensors").is_file():
        return None
    try:
        summary = json.loads((run / "summary.json").read_text(encoding="utf-8"))
        config = json.loads((run / "config.json").read_text(encoding="utf-8"))
        end = config["train"]["total_steps"]
    except (OSError, ValueError, TypeError, KeyError):
        return None
    if not isinstance(summary, dict) or summary.get("interrupted") is not False:
        return None
    steps = summary.get("env_steps")
    if type(steps) is not int or type(end) is not int:
        return None
    return steps if steps >= end or summary.get("stopped_early") is True else None


#: What ``--resume`` may change; every other option of ``train`` is a setting of the run itself.
_RESUME_OPTIONS = frozenset({"resume", "total_steps", "threads", "device", "progress"})


def _refuse_run_settings_on_resume(ctx: typer.Context) -> None:
    """A resumed run keeps the settings it was started with, so a setting given next to
    ``--resume`` (which would otherwise be silently ignored) is an error naming it."""
    given = [
        p
        for p in ctx.command.params
        if p.name not in _RESUME_OPTIONS
        and getattr(ctx.get_parameter_source(p.name), "name", "DEFAULT")
        not in ("DEFAULT", "DEFAULT_MAP")
    ]
    if given:
        # (a flag pair such as --curriculum/--no-curriculum is named as a pair: click does not
        # record which of the two was given)
        names = ", ".join("/".join(p.opts + p.secondary_opts) for p in given)
        raise GatetraceError(
            f"--resume continues a run under the settings it was started with; {names} cannot "
            "be given with it (only --total-steps, --threads, --device and --progress can)"
        )


def assignments(option: str, items: list[str] | None) -> dict[str, object]:
    """``FIELD=JSON`` items as a dict (a value that is not JSON is taken as a string, but one
    that starts as a JSON object, list or string and does not parse is refused: a missing
    brace or quote would otherwise reach the config as a string)."""
    out: dict[str, object] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise GatetraceError(f"{option} expects FIELD=VALUE, got {item!r}")
        if key in out:  # (the last was kept without a word, as an option given twice is not)
            raise GatetraceError(f"{option} {key} is given twice: give each field once")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError as exc:
            if value.lstrip()[:1] in ("{", "[", '"'):
                at = "" if exc.msg.endswith(" at") else " at"  # ("Unterminated string starting at")
                raise GatetraceError(
                    f"{option} {key}: {value!r} is not valid JSON "
                    f"({exc.msg}{at} character {exc.pos + 1})"
                ) from None
            out[key] = value
    return out


def record_demos(
    out: Annotated[Path, typer.Option("--out", help="Demonstration file to write (.npz).")],
    env_preset: EnvPresetOpt = "default",
    env_set: EnvSetOpt = None,
    episodes: Annotated[int, typer.Option(help="Episodes to fly.")] = 100,
    seed: Annotated[int, typer.Option(help="Episode i flies the env's seed SEED + i.")] = 0,
    preference_aware: Annotated[
        bool,
        typer.Option(
            "--preference-aware/--shortest",
            help="Plan each route for the episode's preference (time against coverage), or "
            "fly the shortest whatever it is.",
        ),
    ] = False,
    progress: ProgressOpt = True,
) -> None:
    """Fly the scripted pilot and store its successful episodes for train --demos FILE."""
    from gatetrace._io import check_writable_file
    from gatetrace._progress import progress_shown
    from gatetrace.commands._site import say_if_library_builds
    from gatetrace.env import env_preset as make_env_config
    from gatetrace.train.demos import check_demo_path, load_demos, record_scripted, save_demos

    check_writable_file(out)  # (a folder was "must end in .npz, got NAME")
    check_demo_path(out)  # before the episodes are flown (minutes on the built-in city)
    if out.name == "demos.npz" and (out.parent / "config.json").is_file():
        # (a run's own copy, which --resume clones: it went on cloning other demonstrations
        # than it started with, without a word)
        raise GatetraceError(
            f"{out} is the copy of its demonstrations that the run in {out.parent} clones "
            "(on --resume too), which record-demos would replace; name another file with --out "
            "and start a new run with --demos FILE"
        )
    if out.is_file():  # (a wind field library, an .npz too, was replaced without a word)
        try:
            load_demos(out)
        except GatetraceError:
            raise GatetraceError(
                f"{out} exists and is not a demonstration file, which record-demos would "
                "replace; remove it or name another file with --out"
            ) from None
    config = make_env_config(env_preset, **assignments("--env-set", env_set))
    say_if_library_builds(config)  # before minutes of solving
    demos = record_scripted(
        config, episodes, seed=seed, progress=progress_shown(progress),
        preference_aware=preference_aware,
    )  # fmt: skip
    save_demos(out, demos)
    m = demos.meta
    typer.echo(
        f"wrote {out}: {demos.steps} steps of "
        f"{counted(m['episodes_kept'], 'successful episode')} "
        f"({m['episodes_failed']} of {m['episodes_flown']} failed and were left out)"
    )


def register(app: typer.Typer) -> None:
    """Add this stage's commands to the main app."""
    app.command("train")(train)
    app.command("record-demos")(record_demos)
