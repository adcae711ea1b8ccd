"""``gatetrace run``: the whole pipeline (thin wrapper over :mod:`gatetrace.pipeline`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def run(
    budget: Annotated[
        str | None,
        typer.Option(
            help="quick (from the shipped pretrained runs), full or paper. Default: the "
            "folder's own (its pipeline.json), else quick (a folder of products without its "
            "pipeline.json is refused).",
            show_default=False,
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            "-o",
            help="Pipeline folder. Default: runs/BUDGET (runs/quick without --budget).",
            show_default=False,
        ),
    ] = None,
    stage: Annotated[
        list[str] | None,
        typer.Option(
            "--stage",
            help="Run only this stage (repeatable): train, rollout, analyze, explain, report.",
        ),
    ] = None,
    variant: Annotated[
        list[str] | None,
        typer.Option(
            "--variant",
            help="Only this variant's train, rollout, analyze and explain stages (repeatable): "
            "ungated, constrained, unconstrained. The report covers every variant traced in the "
            "folder.",
        ),
    ] = None,
    seed: Annotated[
        int | None,
        typer.Option(
            help="Seed of the training (budgets that train; the quick budget's shipped runs "
            "were trained with seed 0) and of the rollouts. Default: the folder's own, else 0 "
            "(as for --budget).",
            show_default=False,
        ),
    ] = None,
    threads: Annotated[
        int | None,
        typer.Option(
            help="torch and numba threads for training (budgets that train; the rollout and "
            "explain stages use 1). Default: 1, and a resumed run its own.",
            show_default=False,
        ),
    ] = None,
    force: Annotated[
        bool, typer.Option(help="Redo every stage, discarding earlier products.")
    ] = False,
    progress: Annotated[
        bool,
        typer.Option(help="Show progress bars (training, rollouts, explain, report) on stderr."),
    ] = True,
    env_set: Annotated[
        list[str] | None,
        typer.Option(
            "--env-set",
            help="Override an EnvConfig field of the runs trained here, FIELD=JSON (repeatable; "
            "e.g. city=site.geojson). Not with --budget quick. Default where the train stage "
            "runs: the folder's own (its pipeline.json).",
        ),
    ] = None,
) -> None:
    """Train → rollouts → analysis → explain → report, resumable; each stage can be rerun alone."""
    from gatetrace._progress import progress_shown
    from gatetrace._stop import resume_note
    from gatetrace.commands.train import assignments
    from gatetrace.errors import GatetraceError
    from gatetrace.pipeline import (
        BUDGETS,
        VARIANTS,
        check_pipeline_folder,
        checked_stages,
        recorded_state,
        run_pipeline,
        setting_text,
        unrecorded_products,
    )

    folder = out if out is not None else Path("runs") / (budget or "quick")
    # (a training run, an analysis, a report, a pipeline's own folder: the pipeline's products
    # went in beside that one's; before the budget and seed taken from the folder are said:
    # they were, then the error)
    check_pipeline_folder(folder)
    checked_stages(tuple(stage) if stage else None, tuple(variant) if variant else VARIANTS)
    env = assignments("--env-set", env_set)
    trains = not stage or "train" in stage
    if budget is None or seed is None or (trains and not env):
        # a folder's later stages need not be told its budget and seed again, nor --force,
        # which redoes the folder (a full run is not replaced by the quick one unasked); nor,
        # where runs are trained, its env settings (a site is resumed or redone on its site)
        try:
            have = recorded_state(folder) or {}  # (a record holds both)
        except GatetraceError:
            if not force:
                raise
            have = {}  # (--force replaces a record it cannot read)
        if not have and not force and (budget is None or seed is None):
            # (its record deleted: the quick budget and seed 0 were taken, a full run's runs
            # kept as finished and the shipped ones copied for the others, a mix of the two)
            held = unrecorded_products(folder)
            if held is not None:
                missing = " and ".join(
                    f"--{k}" for k, v in (("budget", budget), ("seed", seed)) if v is None
                )
                raise GatetraceError(
                    f"{folder} holds a pipeline's products ({held}) but no pipeline.json, the "
                    "record of the budget and seed they were made with; give the "
                    f"{missing} they were made with (a run with the train stage records them "
                    "again), or use another --out"
                )
        given = {"budget": budget, "seed": seed}
        taken = {k: have[k] for k, v in given.items() if v is None and have}
        budget, seed = taken.get("budget", budget), taken.get("seed", seed)
        chosen = BUDGETS.get("quick" if budget is None else budget)
        if trains and not env and have.get("env") and chosen and not chosen.pretrained:
            env = taken["env"] = dict(have["env"])  # (the quick budget takes none)
        if taken:
            said = ", ".join(f"{k} {setting_text(v)}" for k, v in taken.items())
            typer.echo(f"{said} (from {folder}/pipeline.json)")

    def kept() -> str | None:  # (said after the CLI's "interrupted:" or "terminated:")
        if not folder.is_dir():  # (stopped before anything went into it)
            return None
        again = " (without --force, which would redo them)" if force else ""
        return (
            f"the finished products in {folder} are kept; run the same command again{again} "
            "to resume the pipeline"
        )

    with resume_note(kept):
        path = run_pipeline(
            folder,
            "quick" if budget is None else budget,
            stages=tuple(stage) if stage else None,
            variants=tuple(variant) if variant else VARIANTS,
            seed=0 if seed is None else seed,
            threads=threads,
            force=force,
            progress=progress_shown(progress),
            echo=typer.echo,
            env_overrides=env,
        )
    typer.echo(f"done: {path}")


def register(app: typer.Typer) -> None:
    """Add this stage's commands to the main app."""
    app.command("run")(run)
