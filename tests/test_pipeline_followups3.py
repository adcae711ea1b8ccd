"""Follow-ups of a review of ``gatetrace run``: the wind library line of a build that a stop
left part-solved."""

from __future__ import annotations

import pytest

from gatetrace.errors import GatetraceError
from gatetrace.pipeline import Budget, run_pipeline

TINY = Budget("tiny", preset="cpu", pretrained=False, total_steps=4096, trajectories=2)


def _site_parts(site, monkeypatch, tmp_path):
    """The parts folder of the field library of ``site`` (in a cache of the test's own), made
    with one placeholder part in it."""
    import gatetrace.wind.library as library
    from gatetrace.env.config import env_preset
    from gatetrace.env.core import load_city
    from gatetrace.wind.field import check_field_options

    monkeypatch.setenv("GATETRACE_CACHE", str(tmp_path / "cache"))
    cfg = env_preset("default").replace(city=str(site), geojson_crs="local", wind="field")
    city = load_city(cfg)
    solver, n = check_field_options("field", cfg.wind_options)
    target = library.default_library_path(city, solver, n)
    parts = target.with_name(target.name + ".parts")
    parts.mkdir(parents=True)
    (parts / f"dir000_{library.library_key(city.digest(), solver, n)}.npz").write_bytes(b"")
    return parts


def test_the_wind_library_line_counts_only_the_directions_left_to_solve(
    tmp_path, monkeypatch, geojson_site
):
    # (it said "solving the flow for 24 directions" where a stopped build had solved and kept
    # some, which the build does not solve again; `train` and `demo` said the count left)
    import gatetrace.wind.field as field
    import gatetrace.wind.library as library

    site = geojson_site([(300, 300, 380, 360, 40)])
    parts = _site_parts(site, monkeypatch, tmp_path)
    solved: list[int] = []
    monkeypatch.setattr(library, "solved_directions", lambda *a: solved)

    def spy(city, options, *, on_direction=None, progress=None, say=None):
        raise GatetraceError("stopped before solving")

    monkeypatch.setattr(field, "build_field_library", spy)
    env = {"city": str(site), "geojson_crs": "local", "wind": "field"}

    def first_line() -> str:
        lines: list[str] = []
        with pytest.raises(GatetraceError, match="stopped before solving"):
            run_pipeline(tmp_path / "p", TINY, variants=("ungated",), progress=False,
                         echo=lines.append, env_overrides=env)  # fmt: skip
        return next(line for line in lines if line.startswith("wind    no field library"))

    said = "wind    no field library for city 'site' yet: solving the flow for "
    assert first_line() == said + (
        "24 directions (minutes each; an interrupted build keeps its finished ones)"
    )
    solved[:] = [0, 2, 5]
    assert first_line() == said + (
        f"21 of its 24 directions (minutes each; the other 3 were solved by a build that "
        f"stopped, kept in {parts})"
    )
    assert not (tmp_path / "p").exists()


def test_a_stop_in_the_wind_library_build_says_its_parts_are_kept(
    tmp_path, monkeypatch, geojson_site, capsys
):
    # (it said "interrupted" alone: the pipeline folder, made for its lock and still empty, is
    # removed, so the pipeline had nothing to say, though the build keeps its finished parts)
    import gatetrace.pipeline as pipeline
    import gatetrace.wind.field as field
    import gatetrace.wind.library as library
    from gatetrace.cli import main

    site = geojson_site([(300, 300, 380, 360, 40)])
    parts = _site_parts(site, monkeypatch, tmp_path)
    monkeypatch.setattr(library, "solved_directions", lambda *a: [0, 2, 5])

    def spy(city, options, *, on_direction=None, progress=None, say=None):
        raise KeyboardInterrupt

    monkeypatch.setattr(field, "build_field_library", spy)
    monkeypatch.setitem(pipeline.BUDGETS, "full", Budget("full", **{
        k: getattr(TINY, k) for k in ("preset", "pretrained", "total_steps", "trajectories")
    }))  # fmt: skip
    out = tmp_path / "p"
    argv = [
        "run",
        "--budget",
        "full",
        "--out",
        str(out),
        "--variant",
        "ungated",
        "--no-progress",
        "--env-set",
        f"city={site}",
        "--env-set",
        "geojson_crs=local",
    ]
    assert main(argv) == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"interrupted: the wind library's parts (3 of 24 directions solved) are kept in {parts}, "
        "which the next build of it resumes; run the same command again to resume it"
    )
    assert not out.exists()


@pytest.mark.parametrize("stages", [["rollout"], ["analyze", "report"]])
def test_threads_without_the_train_stage_are_refused(tmp_path, capsys, stages):
    from gatetrace.cli import main

    # (--threads is the training's; without the train stage it was ignored without a word, as
    # the quick budget's was before it was refused)
    out = tmp_path / "f"
    named = [w for s in stages for w in ("--stage", s)]
    assert main(["run", "--budget", "full", "--threads", "2", "--out", str(out), *named]) == 2
    assert capsys.readouterr().err.strip() == (
        "error: --threads is the training's thread count, and the train stage is not run (the "
        "rollout and explain stages fly on one thread); leave it out"
    )
    assert not out.exists()


@pytest.mark.parametrize("command", ["train", "run", "demo", "record-demos"])
def test_a_field_given_twice_to_env_set_is_refused(tmp_path, capsys, command):
    """--env-set dt_s=0.5 --env-set dt_s=1 kept the last without a word (run recorded 1)."""
    from gatetrace.cli import main

    out = tmp_path / ("d.npz" if command == "record-demos" else "out")
    twice = ["--env-set", "dt_s=0.5", "--env-set", "dt_s=1"]
    args = {"run": ["run", "-o", str(out), "--budget", "full"], "demo": ["demo", "--out", str(out)]}
    argv = args.get(command, [command, "--out", str(out)]) + twice + ["--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: --env-set dt_s is given twice: give each field once"]
    assert not out.exists()
