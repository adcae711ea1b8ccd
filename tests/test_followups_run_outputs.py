"""Follow-ups of earlier reviews: the pipeline's progress bars of its rollout, explain and
report stages; a file where a folder swap moves the earlier folder aside, refused before the
work; the directions a stopped library build keeps."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from gatetrace.cli import main
from gatetrace.errors import GatetraceError
from gatetrace.pipeline import Budget, run_pipeline
from test_pipeline import _files

#: The shipped pretrained runs (copied, not trained) flown once: a pipeline in seconds.
ONE_FLIGHT = Budget("one-flight", preset="cpu", pretrained=True, total_steps=None, trajectories=1)


def _contents(folder: Path) -> dict[str, bytes]:
    """Every file below ``folder`` (by its path there) with its bytes."""
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in _files(folder)}


# --- the pipeline's progress bars -------------------------------------------------------------


def test_the_pipelines_rollout_explain_and_report_show_bars_and_write_the_same_files(
    tmp_path, capsys, monkeypatch
) -> None:
    # (only the training had a bar: the rollouts, the explain stage and the report ran for
    # many seconds without one, where gatetrace rollout, explain and report show theirs)
    monkeypatch.setenv("TTY_COMPATIBLE", "1")  # (stderr taken for a terminal)
    off = tmp_path / "off" / "pipe"
    run_pipeline(off, ONE_FLIGHT, variants=("ungated",), progress=False)
    assert capsys.readouterr().err == ""  # (nothing of a bar without progress)
    bar = tmp_path / "bar" / "pipe"
    shutil.copytree(off, bar)
    stages = ("rollout", "explain", "report")  # (named: each is done again)
    run_pipeline(bar, ONE_FLIGHT, stages=stages, variants=("ungated",), progress=True)
    err = capsys.readouterr().err
    assert "rollout ungated" in err and "1/1 trajectories ended" in err, err
    assert "explain ungated" in err and "integrated gradients" in err, err
    assert "report" in err and "steps" in err and "done" in err, err
    # the display changes nothing in what is written
    assert _contents(bar) == _contents(off)


# --- a file where a swap moves the earlier folder aside, refused before the work ---------------


def _aside_error(out: Path) -> str:
    """The refusal of :func:`gatetrace._io.check_swap_aside` of a file at ``.NAME.old``."""
    return (
        f"cannot write into {out}: {out.with_name(f'.{out.name}.old')}, where the folder it "
        "replaces is moved aside, is a file, not a folder; remove it or name another folder"
    )


def test_explain_refuses_a_file_where_its_results_go_aside_before_the_work(
    tmp_path, capsys, monkeypatch
) -> None:
    # (checked only by the swap, after the minutes of explain work)
    import gatetrace.explain.run as explain_run
    from gatetrace.train.pretrained import pretrained_run

    def worked(*_args, **_kw):
        raise AssertionError("the explain work ran before the refusal")

    monkeypatch.setattr(explain_run, "explain_run", worked)
    traces = tmp_path / "t.parquet"
    traces.write_bytes(b"traces")  # (not read: the refusal comes first)
    out = tmp_path / "ex"
    out.mkdir()  # (an empty folder, which explain uses)
    out.with_name(".ex.old").write_text("mine")
    before = _files(tmp_path)
    args = ["explain", str(pretrained_run("ungated")), str(traces), "-o", str(out)]
    assert main([*args, "--no-progress"]) == 2
    assert capsys.readouterr().err == f"error: {_aside_error(out)}\n"
    assert _files(tmp_path) == before
    from gatetrace.explain.run import check_results_folder

    with pytest.raises(GatetraceError) as err:  # (for every caller of the check)
        check_results_folder(out)
    assert str(err.value) == _aside_error(out)


@pytest.mark.parametrize("product", ["report", "explain/ungated"])
def test_the_pipeline_refuses_a_file_where_a_product_goes_aside_before_any_stage(
    tmp_path, product
) -> None:
    # (the report's and explain folder's swaps refused it after the stages before them)
    out = tmp_path / "pipe"
    folder = out / product
    folder.mkdir(parents=True)
    if product == "report":
        (folder / "report.html").write_text("earlier")
    folder.with_name(f".{folder.name}.old").write_text("mine")
    before = _files(tmp_path), sorted(tmp_path.rglob("*"))
    with pytest.raises(GatetraceError) as err:
        run_pipeline(out, ONE_FLIGHT, variants=("ungated",), progress=False)
    assert str(err.value) == _aside_error(folder)
    assert (_files(tmp_path), sorted(tmp_path.rglob("*"))) == before  # (nothing made first)


# --- the directions a library build stopped midway keeps ---------------------------------------


def test_a_stopped_library_builds_note_counts_only_the_parts_the_next_build_keeps(
    tmp_path, monkeypatch
) -> None:
    # (every dir*_KEY.npz was counted "solved": one of another gatetrace version, or a damaged
    # one, is solved again by the next build)
    import json

    import gatetrace
    from gatetrace.commands._site import _library_kept
    from gatetrace.env.config import env_preset
    from gatetrace.env.core import load_city
    from gatetrace.wind.field import check_field_options
    from gatetrace.wind.library import library_cache_path, library_key, solved_directions

    monkeypatch.setenv("GATETRACE_CACHE", str(tmp_path / "cache"))
    options = {"directions": 4, "resolution": 15}
    city = load_city(env_preset("small").replace(wind="field", wind_options=options))
    cfg, directions = check_field_options("field", options)
    key = library_key(city.digest(), cfg, directions)
    target = library_cache_path(key)
    parts = target.with_name(target.name + ".parts")
    parts.mkdir(parents=True)
    field = np.zeros((3, 2, 2, 2), np.float32)
    stats = np.array(json.dumps({"angle_deg": 0.0}))
    for d, version in ((0, gatetrace.__version__), (1, "0.0.1"), (3, gatetrace.__version__)):
        np.savez(parts / f"dir{d:03d}_{key}.npz", mean=field, rms=field[0], stats=stats,
                 package_version=np.array(version))  # fmt: skip
    (parts / f"dir002_{key}.npz").write_bytes(b"cut short")  # (damaged: solved again)
    assert solved_directions(target, key, directions) == [0, 3]
    assert _library_kept(city, options)() == (
        f"the wind library's parts (2 of 4 directions solved) are kept in {parts}, which the "
        "next build of it resumes"
    )
