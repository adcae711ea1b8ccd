"""Top-level commands of the trace, analysis and report stages (thin wrappers).

``gatetrace rollout MODEL``: record priority traces; ``gatetrace analyze TRACES``: the analysis
protocol, written as JSON and CSV; ``gatetrace report RUN_DIR``: the HTML and Markdown report.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

# Options shared by the commands that fly a model (rollout, evaluate).
ModelArg = Annotated[Path, typer.Argument(help="Model file, checkpoint or training run folder.")]
SampleOpt = Annotated[bool, typer.Option("--sample", help="Sample actions (default: most likely).")]
PreferenceOpt = Annotated[
    float | None,
    typer.Option(help="Fixed preference ω0 in [0, 1] (default: drawn per episode)."),
]
EnvOpt = Annotated[
    str | None,
    typer.Option(help="Env preset name (default: the model's training env settings)."),
]
# The analysis option that explain takes too (its ρ net of time is the analysis's).
TrendDegreeOpt = Annotated[
    int,
    typer.Option(
        "--trend-degree",
        help="The trend in time that ρ net of time takes out: 1 a line in the rank of time "
        "(default), up to 5 a polynomial of that degree (a trend that rises and falls).",
    ),
]


def rollout(
    model: ModelArg,
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Trace file to write (.parquet).")
    ] = Path("traces.parquet"),
    trajectories: Annotated[int, typer.Option(help="Number of trajectories (episodes).")] = 10,
    sample: SampleOpt = False,
    preference: PreferenceOpt = None,
    seed: Annotated[int, typer.Option(help="Trajectory i flies the episode of seed SEED + i.")] = 0,
    max_steps: Annotated[int | None, typer.Option(help="Cap on the steps of a trajectory.")] = None,
    env: EnvOpt = None,
    fault: Annotated[
        list[str] | None,
        typer.Option(
            help="Sensor fault in what the policy sees, TARGETS:KIND@START[-END][,KEY=VALUE] "
            "(e.g. wind:stuck@20, distance:noisy@30,std=0.2; repeatable; docs/monitor.md)."
        ),
    ] = None,
    threads: Annotated[int, typer.Option(help="torch and numba threads.")] = 1,
    progress: Annotated[
        bool, typer.Option(help="Show a progress bar of the steps flown on stderr.")
    ] = True,
) -> None:
    """Fly inference rollouts and record every step's priority trace into a Parquet file."""
    from gatetrace._progress import flight_bar
    from gatetrace._threads import set_compute_threads
    from gatetrace.commands._site import say_if_library_builds
    from gatetrace.trace.faults import parse_fault
    from gatetrace.trace.rollout import RolloutConfig, record_traces

    _check_earlier_traces(out)
    cfg = RolloutConfig(
        trajectories=trajectories,
        deterministic=not sample,
        preference=preference,
        seed=seed,
        max_steps=max_steps,
        faults=tuple(parse_fault(f) for f in fault or ()),
    )
    set_compute_threads(threads)
    with flight_bar(progress, trajectories, "rollout") as shown:
        # (before minutes of solving, once the settings and files are checked)
        path = record_traces(
            model, out, cfg, env_config=env, before_flying=say_if_library_builds, progress=shown
        )
    typer.echo(f"wrote {path}")


def _check_earlier_traces(path: Path) -> None:
    """Refuse an existing ``--out`` file that is not a trace file (a Parquet file of other
    data, say), which the rollouts replaced without a word; a damaged or earlier trace file
    is replaced, as before."""
    from gatetrace.errors import GatetraceError
    from gatetrace.trace.schema import META_KEY

    if not path.is_file():
        return
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        metadata = pq.ParquetFile(path).schema_arrow.metadata or {}
    except (pa.ArrowException, OSError, ValueError):
        return  # (not readable: an earlier trace file cut short, replaced as before)
    if META_KEY not in metadata:
        raise GatetraceError(
            f"{path} exists and is a Parquet file without gatetrace traces, which the rollouts "
            "would replace; remove it or name another file with --out"
        )


def evaluate(
    model: ModelArg,
    episodes: Annotated[
        int | None,
        typer.Option(
            help="Fresh episodes to fly (seeds SEED, SEED+1, …; default 200); with "
            "--preferences, per preference (the same seeds at each; default 50).",
            show_default=False,
        ),
    ] = None,
    sample: SampleOpt = False,
    preference: PreferenceOpt = None,
    seed: Annotated[
        int | None,
        typer.Option(help="Episode i flies the episode of seed SEED + i (default 1000000)."),
    ] = None,
    env: EnvOpt = None,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="Also write the result to this JSON file.")
    ] = None,
    threads: Annotated[int, typer.Option(help="torch and numba threads.")] = 1,
    preferences: Annotated[
        str | None,
        typer.Option(
            help="Evaluate over the preference simplex: a count of ω0 values from 0 to 1 (11: "
            "0, 0.1, …, 1) or comma-separated ω0 values; prints the front, expected utility "
            "and hypervolume (docs/traces.md), --json also writes a CSV beside the JSON.",
            show_default=False,
        ),
    ] = None,
    reference: Annotated[
        str | None,
        typer.Option(
            help="With --preferences: the hypervolume's reference point A,B (J_time, "
            "J_coverage; default: a bound from the reward terms and the time limit).",
            show_default=False,
        ),
    ] = None,
    plot: Annotated[
        Path | None,
        typer.Option(help="With --preferences: write the figure of the front (.png, .pdf, …)."),
    ] = None,
    progress: Annotated[
        bool, typer.Option(help="Report the episodes flown on stderr every 5 s.")
    ] = True,
) -> None:
    """Fly many fresh episodes and report the success rate (95 % interval) and the outcomes;
    with --preferences, at each preference of a grid, and the front over the simplex."""
    from gatetrace._io import check_writable_file
    from gatetrace._threads import set_compute_threads
    from gatetrace.commands._site import say_if_library_builds
    from gatetrace.errors import GatetraceError, counted
    from gatetrace.trace.evaluate import evaluate_model
    from gatetrace.trace.rollout import check_not_an_input, stem_hint

    if preferences is not None:
        return _evaluate_preferences(
            model, preferences, episodes, sample=sample, preference=preference, seed=seed,
            env=env, json_out=json_out, threads=threads, reference=reference, plot=plot,
            progress=progress,
        )  # fmt: skip
    for name, given in (("--reference", reference), ("--plot", plot)):
        if given is not None:
            raise GatetraceError(f"{name} needs --preferences (the evaluation over ω0)")
    episodes = 200 if episodes is None else episodes
    if json_out is not None:
        check_writable_file(json_out)  # before the episodes are flown
        check_not_an_input(json_out, model)
        if json_out.suffix.lower() != ".json":  # (--json e.txt wrote JSON under a .txt name)
            raise GatetraceError(
                f"--json must name a .json file, got {json_out.name}{stem_hint(json_out, '.json')}"
            )
        _check_earlier_result(json_out)
    set_compute_threads(threads)
    seeded = {} if seed is None else {"seed": seed}
    res = evaluate_model(
        model, episodes, env_config=env, deterministic=not sample, preference=preference,
        progress=_progress_printer() if progress else None, **seeded,
        before_flying=say_if_library_builds,  # (before minutes of solving, once all is checked)
    )  # fmt: skip
    lo, hi = res["success_ci95"]
    parts = ", ".join(f"{k} {v}" for k, v in res["outcomes"].items())
    typer.echo(
        f"{res['model']}: success {res['success_rate']:.1%} (95 % interval {lo:.1%}–{hi:.1%}) "
        f"over {counted(episodes, 'episode')}, {res['actions']} actions; {parts}"
    )
    if json_out is not None:
        text = (
            json.dumps(res, indent=2, sort_keys=True, default=str) + "\n"
        )  # (atomic_write_json's)
        _replace_result(json_out, text.encode())
        typer.echo(f"wrote {json_out}")


def _stale_front_csv(json_out: Path) -> Path | None:
    """The CSV table beside ``json_out`` when ``json_out`` is an earlier preference result
    (``kind`` "preference_front") and the CSV its table: a plain evaluation written over it
    removes the table, which otherwise stayed beside the new JSON, out of date."""
    from gatetrace._io import existing_json
    from gatetrace.errors import GatetraceError
    from gatetrace.trace.preferences import check_earlier_csv

    exists, earlier = existing_json(json_out)
    companion = json_out.with_suffix(".csv")
    if not (exists and isinstance(earlier, dict) and earlier.get("kind") == "preference_front"):
        return None
    if not companion.is_file():
        return None
    try:
        check_earlier_csv(companion)
    except GatetraceError:  # (another file: not the result's table, so it stays)
        return None
    return companion


def _evaluate_preferences(
    model: Path,
    preferences: str,
    episodes: int | None,
    *,
    sample: bool,
    preference: float | None,
    seed: int | None,
    env: str | None,
    json_out: Path | None,
    threads: int,
    reference: str | None,
    plot: Path | None,
    progress: bool,
) -> None:
    """``evaluate --preferences``: the evaluation over the preference simplex."""
    from gatetrace._io import check_writable_file
    from gatetrace._threads import set_compute_threads
    from gatetrace.city.plot import check_picture_path
    from gatetrace.commands._site import say_if_library_builds
    from gatetrace.errors import GatetraceError, counted
    from gatetrace.trace import preferences as prefs
    from gatetrace.trace.rollout import check_not_an_input, stem_hint

    if preference is not None:
        raise GatetraceError("--preference fixes one ω0 and --preferences gives a grid; give one")
    grid = prefs.parse_preferences(preferences)
    ref = prefs.parse_reference(reference) if reference is not None else None
    outputs = []
    if json_out is not None:
        csv_out = json_out.with_suffix(".csv")
        for path in (json_out, csv_out):
            check_writable_file(path)
            check_not_an_input(path, model)
        if json_out.suffix.lower() != ".json":
            raise GatetraceError(
                f"--json must name a .json file, got {json_out.name}{stem_hint(json_out, '.json')}"
            )
        _check_earlier_result(json_out)
        prefs.check_earlier_csv(csv_out)
        outputs += [json_out, csv_out]
    fmt = None
    if plot is not None:
        fmt = check_picture_path(plot)
        check_not_an_input(plot, model)
        outputs.append(plot)
    if len({p.resolve() for p in outputs}) < len(outputs):
        raise GatetraceError("--json, its CSV and --plot must be different files")
    episodes = 50 if episodes is None else episodes
    set_compute_threads(threads)
    seeded = {} if seed is None else {"seed": seed}
    res = prefs.evaluate_model_preferences(
        model, grid, episodes, env_config=env,
        deterministic=not sample, reference=ref,
        progress=_progress_printer() if progress else None, **seeded,
        before_flying=say_if_library_builds,  # (before minutes of solving, once all is checked)
    )  # fmt: skip
    # everything made before anything is written (a figure that fails leaves no JSON)
    picture = prefs.plot_front(res, fmt) if fmt is not None else None
    typer.echo(
        f"{res['model']}: {counted(res['episodes'], 'episode')} at each of "
        f"{counted(len(grid), 'preference')}, {res['actions']} actions ({res['wall_s']:.0f} s)"
    )
    typer.echo(prefs.front_table(res))
    files: list[tuple[Path, bytes]] = []
    if json_out is not None:
        text = json.dumps(res, indent=2, sort_keys=True, default=str) + "\n"  # (as the JSON's)
        csv_text = prefs.front_csv(res).encode()
        files += [(json_out, text.encode()), (json_out.with_suffix(".csv"), csv_text)]
    if plot is not None and picture is not None:
        files.append((plot, picture))
    _write_together(files)  # the JSON, its CSV and the figure as one set, or none of them
    if json_out is not None:
        typer.echo(f"wrote {json_out} and {json_out.with_suffix('.csv')}")
    if plot is not None and picture is not None:
        typer.echo(f"wrote {plot}")


def _replace_result(target: Path, data: bytes) -> None:
    """Write ``data`` to ``target`` atomically (a temporary beside it, on disk, renamed onto it)
    and remove the CSV table of the preference result it replaces (:func:`_stale_front_csv`),
    with it. Both are done holding ``target``'s lock (:func:`gatetrace._io.output_lock`, which
    :func:`_write_together` takes too), and the table is looked for then: a preference result
    that another evaluation wrote there during this one's flights is replaced whole, its table
    with it (found before the flights, it stood beside the new plain result). The table is moved
    aside to a temporary of its own name before the rename and deleted after it (also where a
    stop comes just after the rename), and put back where the write fails or is interrupted
    (Ctrl-C, SIGTERM) before the rename. Before, the table was deleted after the rename: killed
    in between, the new result stood beside the old table, which no later run removed (the JSON
    was no preference result any more). Killed (SIGKILL) with the table aside, the old JSON is
    left without it, and the temporary is swept by a later write of the table
    (gatetrace._io.sweep_stale_temporaries)."""
    from gatetrace._io import output_lock

    with output_lock(target):
        _replace_locked(target, data, _stale_front_csv(target))


def _replace_locked(target: Path, data: bytes, stale: Path | None) -> None:
    """:func:`_replace_result`'s write, its lock held."""
    import tempfile

    from gatetrace._io import atomic_path, lock_temporary

    aside: Path | None = None
    lock: int | None = None
    written = None  # (the new file's inode: renamed in when the target has it)
    try:
        with atomic_path(target) as tmp:
            _write_file(tmp, data)
            written = os.stat(tmp).st_ino
            if stale is not None:
                fd, name = tempfile.mkstemp(
                    prefix=f".{stale.name}.", suffix=".tmp", dir=stale.parent
                )
                os.close(fd)
                try:
                    os.replace(stale, name)
                except FileNotFoundError:  # (removed meanwhile: nothing to move aside)
                    os.unlink(name)
                except BaseException:
                    os.unlink(name)
                    raise
                else:
                    aside = Path(name)
                    lock = lock_temporary(aside)  # (a live writer's: not swept meanwhile)
    except BaseException:
        if aside is not None and not _holds(target, written):  # (stopped before the rename)
            os.replace(aside, stale)  # type: ignore[arg-type]
            aside = None
        raise
    finally:
        if lock is not None:
            os.close(lock)
        if aside is not None:
            aside.unlink(missing_ok=True)


def _holds(path: Path, inode: int | None) -> bool:
    """Whether the file at ``path`` is the one of ``inode``."""
    try:
        return inode is not None and os.stat(path).st_ino == inode
    except OSError:
        return False


def _write_file(path: Path, data: bytes) -> None:
    """Write ``data`` to the temporary ``path`` and flush it to disk."""
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _write_together(files: list[tuple[Path, bytes]]) -> None:
    """Write every ``(target, data)`` of ``files`` as one set: each into a temporary beside its
    target (:func:`gatetrace._io.atomic_path`), and only when all are written (and on disk) are
    they renamed onto their targets, one after another. On any failure before that, every
    temporary is removed and every old target is left as it was: a new JSON never stands beside
    an old CSV or another run's figure. Every target's lock (:func:`gatetrace._io.output_lock`)
    is held from before the temporaries are made to after the renames (taken in the order of
    their paths, so that two sets sharing targets never wait for each other), so two
    evaluations writing the same files at once write them one after the other, and the files
    are all of one of them, never the JSON of one beside the CSV of the other. (Only a failing
    rename itself, or the process killed between two renames, could still leave a mix: the
    renames take microseconds; a reader that reads the files in those microseconds can see the
    new JSON beside the old CSV.)"""
    from gatetrace._io import atomic_path, output_lock

    with contextlib.ExitStack() as stack:
        for target in sorted({os.path.realpath(t) for t, _ in files}):
            stack.enter_context(output_lock(target))
        temporaries = [stack.enter_context(atomic_path(target)) for target, _ in files]
        for tmp, (_, data) in zip(temporaries, files, strict=True):
            _write_file(tmp, data)


def _progress_printer(every_s: float = 5.0) -> Callable[[int, int], None]:
    """``progress(done, total)`` for the flights: a line on stderr every ``every_s`` seconds."""
    started = shown = time.monotonic()

    def progress(done: int, total: int) -> None:
        nonlocal shown
        now = time.monotonic()
        if now - shown >= every_s and done < total:
            shown = now
            print(f"flown {done:,} of {total:,} episodes ({now - started:.0f} s)", file=sys.stderr)

    return progress


def _check_earlier_result(path: Path) -> None:
    """Refuse an existing ``--json`` file that is not an earlier evaluation's result: `--json
    RUN_DIR/summary.json` replaced the training run's summary."""
    from gatetrace._io import existing_json
    from gatetrace.errors import GatetraceError
    from gatetrace.trace.preferences import RESULT_KIND

    exists, data = existing_json(path)
    if exists and not (
        isinstance(data, dict)
        and (
            {"success_rate", "success_ci95", "outcomes"} <= set(data)
            or data.get("kind") == RESULT_KIND
        )
    ):
        raise GatetraceError(
            f"{path} exists and is not an earlier evaluation's result (a training run's summary, "
            "another file), which --json would replace; remove it or name another file"
        )


def analyze(
    traces: Annotated[list[Path], typer.Argument(help="One or more trace files (.parquet).")],
    out: Annotated[
        Path,
        typer.Option("--out", "-o", help="Results folder (one subfolder per file if several)."),
    ] = Path("analysis"),
    window: Annotated[
        int | None, typer.Option(help="Sakoe–Chiba radius in steps (default: none).")
    ] = None,
    cost: Annotated[str, typer.Option(help="DTW local cost: abs or sq.")] = "abs",
    delta: Annotated[
        str | None,
        typer.Option(
            help="Comma-separated categories for the delta analysis (default: all; an empty "
            "value is refused)."
        ),
    ] = None,
    example: Annotated[
        int | None,
        typer.Option(
            help="Trajectory id drawn in the figures (default: the first successful one, else "
            "the first)."
        ),
    ] = None,
    delta_of: Annotated[
        str,
        typer.Option(
            "--delta-of",
            help="One-second delta of a vector group: vector (‖o_t − o_t−n‖) or series "
            "(|x_t − x_t−n| of its norm).",
        ),
    ] = "vector",
    alpha: Annotated[
        float, typer.Option(help="Significance level for counting trajectories with p < α.")
    ] = 0.05,
    fdr: Annotated[
        str,
        typer.Option(
            help="Correction of all alignments' p* for testing many at once (q*): bh "
            "(Benjamini–Hochberg) or by (Benjamini–Yekutieli, any dependence)."
        ),
    ] = "bh",
    trend_degree: TrendDegreeOpt = 1,
) -> None:
    """Run the analysis protocol on trace files; write JSON, CSV tables and example arrays."""
    from gatetrace._io import check_writable_dir, check_writable_file
    from gatetrace.analysis import AnalysisConfig, analyze_traces, write_results
    from gatetrace.analysis.protocol import RESULT_FILES
    from gatetrace.errors import GatetraceError
    from gatetrace.trace.schema import read_traces_sha256

    _refuse_a_file_given_twice(traces)
    seen: dict[str, Path] = {}
    for p in traces:
        if p.stem in seen:
            raise GatetraceError(
                f"two trace files have the name {p.stem!r} ({seen[p.stem]} and {p}); results go "
                "to one folder per name, so give them distinct names"
            )
        seen[p.stem] = p
    cats = tuple(c.strip() for c in delta.split(",") if c.strip()) if delta is not None else None
    if cats == ():  # (it skipped the delta analysis without a word)
        raise GatetraceError(
            f"--delta names no category (got {delta!r}); give comma-separated observation "
            "groups, or leave it out for all"
        )
    cfg = AnalysisConfig(
        window=window, cost=cost, delta_categories=cats, example_trajectory=example,
        delta_of=delta_of, alpha=alpha, fdr=fdr, trend_degree=trend_degree,
    )  # fmt: skip
    dests = [out] if len(traces) == 1 else [out / p.stem for p in traces]
    for dest in dests:  # every result file's place first: one in the way writes nothing
        check_writable_dir(dest)
        _refuse_a_folder_of_other_files(dest, RESULT_FILES)
        for name in RESULT_FILES:
            check_writable_file(dest / name)

    # every file read and analysed before any result is written: a file that fails (unreadable,
    # without the --example trajectory or a --delta group) leaves no other file's results behind;
    # each is read once, its checksum of the bytes analysed (hashed after the analysis, it was
    # of another file if the trace file was replaced meanwhile)
    def one(path: Path) -> tuple[str, Any]:
        tr, sha = read_traces_sha256(path)
        try:
            return sha, analyze_traces(tr, cfg)
        except GatetraceError as exc:  # (of several files, which one lacks the --example)
            raise GatetraceError(f"trace file {path}: {exc}") from None

    done = [one(p) for p in traces]  # (one file's traces in memory at a time)
    for (sha, res), dest in zip(done, dests, strict=True):
        write_results(res, dest, trace_sha256=sha)
        typer.echo(f"wrote {dest}/analysis.json and tables")


def report(
    sources: Annotated[
        list[Path],
        typer.Argument(
            help="A pipeline folder (traces/, and train/, analysis/), or trace files (.parquet; "
            "then --out is needed).",
            show_default=False,
        ),
    ],
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="Report folder (default RUN_DIR/report)."),
    ] = None,
    progress: Annotated[
        bool,
        typer.Option(help="Show a progress bar of the analyses and figures on stderr."),
    ] = True,
) -> None:
    """Write the HTML and Markdown report with every figure and table of the run."""
    from gatetrace._progress import step_bar
    from gatetrace.errors import GatetraceError
    from gatetrace.report import write_report, write_trace_report

    one = sources[0]
    # a pipeline folder (a missing one is named so); an existing file is a trace file whatever
    # its suffix (it was taken for a run folder "that does not exist")
    if len(sources) == 1 and (one.is_dir() or (not one.exists() and one.suffix != ".parquet")):
        with step_bar(progress, "report") as shown:
            path = write_report(one, out, progress=shown)
    elif out is None:
        missing = next((p for p in sources if not p.exists()), None)
        if missing is not None:  # (it asked for --out, which would not have helped)
            raise GatetraceError(f"trace file {missing} does not exist")
        raise GatetraceError("a report of trace files needs --out (the report folder)")
    else:  # (trace_labels refuses a file given twice, for write_trace_report's callers too)
        with step_bar(progress, "report") as shown:
            path = write_trace_report(sources, out, progress=shown)
    typer.echo(f"wrote {path} and {path.with_suffix('.md')}")


def _refuse_a_folder_of_other_files(dest: Path, ours: tuple[str, ...]) -> None:
    """Refuse an existing results folder ``dest`` that holds anything but ``ours`` (an earlier
    analysis's files, which are replaced) and hidden files: `analyze --out` into a pipeline's
    `traces/` or any folder of the user's silently replaced same-named files there, where
    `report`, `explain` and `monitor` refuse a folder that is not theirs."""
    from gatetrace.errors import GatetraceError

    if not dest.is_dir():
        return
    others = sorted(p.name for p in dest.iterdir() if p.name not in ours and p.name[:1] != ".")
    if others:
        shown = ", ".join(others[:3]) + (f" and {len(others) - 3} more" if len(others) > 3 else "")
        raise GatetraceError(
            f"{dest} holds files that are not an analysis's ({shown}); name a new folder with "
            "--out, or an earlier analysis folder (whose results are replaced)"
        )


def _refuse_a_file_given_twice(paths: list[Path]) -> None:
    """Refuse a trace file named twice (``a.parquet ./a.parquet`` too): it was "two trace files
    have the name 'a' (a.parquet and a.parquet)", as if they were two files."""
    from gatetrace.errors import GatetraceError

    seen: set[Path] = set()
    for p in paths:
        where = p.expanduser().resolve()
        if where in seen:
            raise GatetraceError(f"{p} is given twice; give each trace file once")
        seen.add(where)


def register(app: typer.Typer) -> None:
    """Add this stage's commands to the main app."""
    app.command("rollout")(rollout)
    app.command("evaluate")(evaluate)
    app.command("analyze")(analyze)
    app.command("report")(report)
