"""Follow-ups of earlier reviews: the pipeline's progress bars of its rollout, explain and
report stages; a file where a folder swap moves the earlier folder aside, refused before the
work; the directions a stopped library build keeps; the commands' imports of public names
only; a malformed mask inside a vector env's final_info."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from gatetrace.cli import main
from gatetrace.errors import GatetraceError
from gatetrace.pipeline import Budget, run_pipeline
from gatetrace.trace.env_rollout import rollout_env
from test_own_env_inputs import FinalInfo, one_error, policy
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
        (folder / "report.html").write_text("<title>gatetrace report: earlier</title>")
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


# --- the commands import public names only -----------------------------------------------------


def _private_names_imported(source: Path) -> list[str]:
    """``module.name`` of each private name (a leading ``_``, not a dunder, not a module: the
    package's own ``_io``, ``_site`` … are its helpers) that ``source`` imports from a gatetrace
    module, or reads as an attribute of a gatetrace module it imported."""
    import ast
    import importlib.util

    def private(name: str) -> bool:
        return name.startswith("_") and not name.startswith("__")

    def a_module(dotted: str) -> bool:
        try:
            return importlib.util.find_spec(dotted) is not None
        except ModuleNotFoundError:  # (a name in a module, not in a package)
            return False

    tree = ast.parse(source.read_text(encoding="utf-8"))
    found, modules = [], {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "gatetrace":
            for alias in node.names:
                dotted = f"{node.module}.{alias.name}"
                if private(alias.name) and not a_module(dotted):
                    found.append(dotted)
                else:  # (a public name, or a module of the package: its attributes are read)
                    modules[alias.asname or alias.name] = dotted
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "gatetrace":
                    modules[alias.asname or alias.name.split(".")[0]] = alias.name
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                and node.value.id in modules and private(node.attr)):  # fmt: skip
            found.append(f"{modules[node.value.id]}.{node.attr}")
    return sorted(set(found))


def test_the_commands_import_no_private_name_of_a_gatetrace_module() -> None:
    # (commands/wind.py imported wind.library's _angles and wind.surrogate's _load_tensors)
    import gatetrace
    import gatetrace.wind.library as library
    import gatetrace.wind.surrogate as surrogate

    commands = sorted((Path(gatetrace.__file__).parent / "commands").glob("*.py"))
    assert len(commands) > 5
    found = {p.name: _private_names_imported(p) for p in commands}
    assert {name: names for name, names in found.items() if names} == {}
    assert "direction_angles" in library.__all__ and "load_tensors" in surrogate.__all__
    assert not hasattr(library, "_angles") and not hasattr(surrogate, "_load_tensors")
    np.testing.assert_array_equal(library.direction_angles(4), [0.0, 90.0, 180.0, 270.0])
    with pytest.raises(GatetraceError, match=r"whole number in \[1, 360\], got 2\.5$"):
        library.direction_angles(2.5)


def test_the_check_of_private_imports_sees_them(tmp_path) -> None:
    # (the check itself: a private function imported or read is named, a private module not)
    source = tmp_path / "cmd.py"
    source.write_text(
        "from gatetrace import _io, __version__\n"
        "from gatetrace.wind.library import _read_part, library_key\n"
        "import gatetrace.wind.surrogate as s\n"
        "_io._swap(1, 2)\n_io.swap_in_folder(1, 2)\ns._load(3)\n",
        encoding="utf-8",
    )
    assert _private_names_imported(source) == [
        "gatetrace._io._swap", "gatetrace.wind.library._read_part", "gatetrace.wind.surrogate._load"
    ]  # fmt: skip


# --- a malformed mask inside a vector env's final_info -----------------------------------------


class FinalMask(FinalInfo):
    """:class:`FinalInfo`'s SameStep env of one-step episodes that succeed, Gymnasium's form,
    with ``mask`` as the mask of its ending steps' ``is_success`` in ``final_info``."""

    def __init__(self, mask: object) -> None:
        super().__init__("gymnasium")
        self.mask = mask

    def step(self, actions):
        obs, reward, term, trunc, info = super().step(actions)
        info["final_info"]["_is_success"] = self.mask
        return obs, reward, term, trunc, info


@pytest.mark.parametrize(
    ("mask", "got"),
    [(np.array([True]), r"shape \(1,\) of bool"),  # (broadcast over both rows)
     (np.array([1, 0]), r"shape \(2,\) of int64"),  # (taken as flags)
     (np.array([True, False, True]), r"shape \(3,\) of bool"),  # (numpy's ValueError)
     ("yes", r"shape \(\) of <U3")],
)  # fmt: skip
def test_a_final_info_mask_of_another_form_than_gymnasiums_is_one_error(mask, got) -> None:
    # (converted without a word, as top-level masks are not: the rows it marked were taken)
    from gatetrace.train.trainer import ending_infos

    ended = np.array([True, False])
    infos = {"is_success": np.zeros(2, bool), "_final_info": ended,
             "final_info": {"is_success": np.ones(2, bool), "_is_success": ended}}  # fmt: skip
    np.testing.assert_array_equal(ending_infos(infos, 2)["is_success"], ended)
    infos["final_info"]["_is_success"] = mask
    error = (
        r"^the env's info\['final_info'\]\['_is_success'\] must be Gymnasium's mask of the "
        rf"sub-envs that gave info\['final_info'\]\['is_success'\], \[2\] flags, got {got}$"
    )
    one_error(lambda: ending_infos(infos, 2), error)  # (the trainer's reading)
    one_error(lambda: rollout_env(policy(), FinalMask(mask)), error)  # (the rollout's)
