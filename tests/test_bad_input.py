"""Bad input a user could give the train, city, wind and demo commands: one line naming what is
wrong, exit status 2, nothing written."""

from __future__ import annotations

from pathlib import Path

import pytest

from gatetrace.cli import main
from gatetrace.errors import GatetraceError


def test_a_missing_or_folder_library_is_named_as_such(tmp_path: Path, capsys) -> None:
    # (both read "is not a readable wind field library ([Errno 2] No such file or directory…")
    from gatetrace.wind.library import FieldLibrary

    missing, folder = tmp_path / "typo.npz", tmp_path / "libs"
    folder.mkdir()
    with pytest.raises(GatetraceError, match=f"^wind field library {missing} does not exist"):
        FieldLibrary.load(missing)
    with pytest.raises(GatetraceError, match=f"^wind field library {folder} is a folder"):
        FieldLibrary.load(folder)
    picture = tmp_path / "w.png"
    for lib, why in ((missing, "does not exist"), (folder, "is a folder, not a file")):
        assert main(["wind", "show", "--city", "small", "--library", str(lib),
                     "--out", str(picture)]) == 2  # fmt: skip
        err = capsys.readouterr().err
        assert err == f"error: wind field library {lib} {why}\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["libs"]


def test_a_city_file_with_nan_coordinates_names_them_without_a_warning(
    tmp_path: Path, capsys
) -> None:
    # (shapely warned "invalid value encountered in linearrings", then the footprint read
    # "degenerate (area nan m² or self-intersecting)")
    import json
    import warnings

    from gatetrace.city import small_city

    data = small_city().to_dict()
    data["buildings"][2]["exterior"][1][0] = float("nan")
    city_file = tmp_path / "city.json"
    city_file.write_text(json.dumps(data), encoding="utf-8")  # (NaN, as Python's json writes it)
    picture = tmp_path / "w.png"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(["wind", "show", "--city-file", str(city_file), "--out", str(picture)]) == 2
    assert [str(w.message) for w in caught] == []
    assert capsys.readouterr().err == (
        f"error: city file {city_file}: building 2 has non-finite coordinates (NaN or ±inf)\n"
    )
    assert not picture.exists()


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda d: d["buildings"][0].update(height_m=True),
         "building 0's height_m must be a number, got True"),
        (lambda d: d["buildings"][1].update(height_m="tall"),
         "building 1's height_m must be a number, got 'tall'"),
        (lambda d: d.update(size_m=[914.4]), "the city's size_m must be a number, got [914.4]"),
        (lambda d: d["buildings"][2]["exterior"][1].__setitem__(0, False),
         "building 2 has a coordinate that is not a number (False)"),
        (lambda d: d.update(towers=[[1.0, None]]), "tower 0's y must be a number, got None"),
        (lambda d: d.update(tower=d.pop("towers")),
         "the city has the unknown key 'tower' (its keys are name, size_m, ceiling_m, "
         "coverage_radius_m, towers, buildings)"),
        (lambda d: d.pop("buildings"),
         "the city has no 'buildings' entry (its keys are name, size_m, ceiling_m, "
         "coverage_radius_m, towers, buildings)"),
        (lambda d: [d.pop("size_m"), d.pop("ceiling_m")],
         "the city has no 'size_m', 'ceiling_m' entries (its keys are name, size_m, ceiling_m, "
         "coverage_radius_m, towers, buildings)"),
        (lambda d: d["buildings"][1].pop("exterior"),
         "building 1 has no 'exterior' entry (its keys are height_m, exterior, holes)"),
        (lambda d: d["buildings"].__setitem__(2, [1, 2]),
         "building 2 must be a JSON object, got list"),
        (lambda d: d["buildings"][3].update(roof="flat", colour="red"),
         "building 3 has the unknown keys 'colour', 'roof' (its keys are height_m, exterior, "
         "holes)"),
    ],
)  # fmt: skip
def test_a_city_file_value_or_key_it_cannot_read_is_one_error(tmp_path: Path, capsys, edit, needle):
    # (float() took a height of true as 1 m without a word; a text of a number is read as it;
    # "tower" for "towers" gave a city without towers, and a wind picture of it, without a word)
    import json

    from gatetrace.city import small_city

    data = small_city().to_dict()
    edit(data)
    city_file = tmp_path / "city.json"
    city_file.write_text(json.dumps(data), encoding="utf-8")
    picture = tmp_path / "w.png"
    assert main(["wind", "show", "--city-file", str(city_file), "--out", str(picture)]) == 2
    assert capsys.readouterr().err == f"error: city file {city_file}: {needle}\n"
    assert not picture.exists()


def test_demo_takes_the_env_settings_a_geojson_site_needs(tmp_path: Path, capsys) -> None:
    # (a site without heights was "give a default height (--default-height or EnvConfig…)",
    # neither of which the demo took: it could not fly such a site at all)
    import json

    def box(x: float, y: float) -> list[list[float]]:
        return [[x, y], [x + 40, y], [x + 40, y + 40], [x, y + 40], [x, y]]

    site = tmp_path / "site.geojson"
    site.write_text(json.dumps({
        "type": "FeatureCollection",
        "crs": {"type": "name", "properties": {"name": "local"}},
        "features": [
            {"type": "Feature", "properties": {"height": 20},
             "geometry": {"type": "Polygon", "coordinates": [box(300, 300)]}},
            {"type": "Feature", "properties": {},
             "geometry": {"type": "Polygon", "coordinates": [box(500, 500)]}},
        ],
    }), encoding="utf-8")  # fmt: skip
    out = tmp_path / "demo"
    demo = [
        "demo",
        "--env-preset",
        "small",
        "--city",
        str(site),
        "--episodes",
        "1",
        "--out",
        str(out),
    ]
    assert main(demo) == 2
    err = capsys.readouterr().err
    assert "give a default height (--default-height, or --env-set geojson_default_height_m=H" in err
    assert main([*demo, "--env-set", "city=small"]) == 2
    assert capsys.readouterr().err == (
        "error: --city and --env-set city=… name the city twice; give one\n"
    )
    assert not out.exists()
    assert (
        main([*demo, "--env-set", "geojson_default_height_m=12", "--env-set", "resolution_m=8"])
        == 0
    )
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert summary["config"]["geojson_default_height_m"] == 12
    untagged = (
        "no GeoJSON polygon is tagged a building (a building property such as building=yes), "
        "so all 2 polygons without a building tag were taken as buildings"
    )
    assert summary["city"] == {
        "name": "site", "digest": summary["city"]["digest"], "buildings": 2, "notes": [untagged]
    }  # fmt: skip


def test_resume_of_a_pipeline_folder_names_its_runs(tmp_path: Path, capsys) -> None:
    # (it read "has no checkpoint to resume from", as if the pipeline's runs were lost)
    pipeline = tmp_path / "runs"
    (pipeline / "train" / "ungated").mkdir(parents=True)
    (pipeline / "pipeline.json").write_text('{"budget": "full"}', encoding="utf-8")
    assert main(["train", "--resume", str(pipeline), "--no-progress"]) == 2
    assert capsys.readouterr().err == (
        f"error: {pipeline} is a pipeline folder (its pipeline.json), whose runs are in "
        f"{pipeline / 'train'}/<variant>/: resume one of them with --resume, or the whole "
        f"pipeline with gatetrace run --out {pipeline}\n"
    )
    assert sorted(p.name for p in pipeline.iterdir()) == ["pipeline.json", "train"]
    assert list((pipeline / "train" / "ungated").iterdir()) == []


@pytest.mark.parametrize("command", ["rollout", "evaluate"])
def test_a_pipeline_folder_given_for_a_run_names_its_runs(
    tmp_path: Path, capsys, command: str
) -> None:
    # (it read "holds neither model.safetensors nor a checkpoint", as if nothing were trained)
    pipeline = tmp_path / "runs"
    for variant in ("ungated", "constrained"):
        (pipeline / "train" / variant).mkdir(parents=True)
        (pipeline / "train" / variant / "model.safetensors").write_bytes(b"x")
    (pipeline / "train" / "unconstrained").mkdir()  # (not trained yet)
    (pipeline / "pipeline.json").write_text('{"budget": "full"}', encoding="utf-8")
    out = ["--out", str(tmp_path / "t.parquet")] if command == "rollout" else []
    assert main([command, str(pipeline), *out]) == 2
    assert capsys.readouterr().err == (
        f"error: {pipeline} is a pipeline folder (its pipeline.json), whose runs are in "
        f"{pipeline / 'train'}/<variant>/ (constrained, ungated): name one of them\n"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["runs"]


def test_a_network_too_large_for_the_memory_is_refused_before_any_work(
    tmp_path: Path, capsys, monkeypatch
) -> None:
    # (--policy-set fusion_width=65536, 4.3 billion weights, was a traceback from torch's
    # allocator, exit status 1, after the demonstrations and the env were made)
    from gatetrace import _memory
    from gatetrace.policy import policy_preset
    from gatetrace.train.run import check_fits_memory

    big = policy_preset("cpu").replace(lstm_hidden=6144)  # 153 million weights: 2.3 GiB
    assert big.num_weights == 152_715_457
    check_fits_memory(big, None, have=3 * 2**30)
    with pytest.raises(GatetraceError, match=r"about 2 GiB to train .* than the 1 GiB of cpu"):
        check_fits_memory(big, None, have=2**30)
    monkeypatch.setattr(_memory, "physical_memory", lambda: 2**30)
    run = tmp_path / "run"
    train = ["train", "--out", str(run), "--env-preset", "small", "--no-progress"]
    assert main([*train, "--policy-set", "lstm_hidden=6144"]) == 2
    assert capsys.readouterr().err == (
        "error: the policy's 152,715,457 weights need about 2 GiB to train (weights, gradients "
        "and Adam's two moments), more than the 1 GiB of cpu memory here; use narrower layers "
        "(--policy-set fusion_width, raw_width, trunk_width, lstm_hidden, …)\n"
    )
    assert not run.exists()


def test_a_run_folder_another_process_trains_in_is_refused(tmp_path: Path, capsys) -> None:
    # (a second `train --resume` of a run still training resumed the same checkpoint, and the
    # two wrote their checkpoints, metrics and model over each other's)
    import fcntl
    import os

    run, new = tmp_path / "run", tmp_path / "new"
    run.mkdir()
    (run / "config.json").write_text("{}", encoding="utf-8")
    new.mkdir()
    held = [os.open(run, os.O_RDONLY), os.open(new, os.O_RDONLY)]
    try:
        for fd in held:  # (another process's lock: flock locks are per open file)
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        for args, folder in (
            (["--resume", str(run)], run),
            (["--out", str(new), "--env-preset", "small"], new),
        ):
            assert main(["train", *args, "--no-progress"]) == 2
            assert capsys.readouterr().err == (
                f"error: {folder} is being trained by another process now (a gatetrace train or "
                "gatetrace run that has not ended): wait for it to end, or stop it, before "
                "training in that folder again\n"
            )
    finally:
        for fd in held:
            os.close(fd)
    assert [p.name for p in run.iterdir()] == ["config.json"] and list(new.iterdir()) == []
    # released: the folder is free again (its config.json is then read, and refused here)
    assert main(["train", "--resume", str(run), "--no-progress"]) == 2
    assert "config.json: run config lacks its 'policy' section" in capsys.readouterr().err


def test_train_refuses_a_folder_with_checkpoints_but_no_run(tmp_path: Path, capsys) -> None:
    # (the new run wrote its checkpoints beside another run's, and --resume then took the
    # newest: the other run's, refused as of other settings or, of the same, resumed from it)
    out = tmp_path / "r"
    (out / "checkpoints").mkdir(parents=True)
    (out / "checkpoints" / "ckpt_0000099.safetensors").write_bytes(b"another run's")
    train = ["train", "--out", str(out), "--env-preset", "small", "--total-steps", "4096"]
    assert main([*train, "--no-progress"]) == 2
    assert capsys.readouterr().err == (
        f"error: {out} holds a run's checkpoints ({out / 'checkpoints'}/ckpt_*.safetensors) but "
        "no config.json: a new run would write its own beside them and --resume would take the "
        "newest of all; give --out a new or empty folder\n"
    )
    assert [p.name for p in out.rglob("*")] == ["checkpoints", "ckpt_0000099.safetensors"]


def test_record_demos_never_replaces_a_runs_own_demonstrations(tmp_path: Path, capsys) -> None:
    # (a run's demos.npz, which --resume clones, was replaced: the resumed run went on cloning
    # other demonstrations than it started with)
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}", encoding="utf-8")
    out = run / "demos.npz"
    record = ["record-demos", "--out", str(out), "--env-preset", "small", "--episodes", "1"]
    assert main([*record, "--no-progress"]) == 2
    assert capsys.readouterr().err == (
        f"error: {out} is the copy of its demonstrations that the run in {run} clones (on "
        "--resume too), which record-demos would replace; name another file with --out and "
        "start a new run with --demos FILE\n"
    )
    assert [p.name for p in run.iterdir()] == ["config.json"]


def test_no_error_message_of_the_package_ends_in_a_full_stop() -> None:
    # the CLI prints "error: <message>", one sentence without a full stop; the wind package's
    # messages ended in one, every other module's in none
    import ast

    import gatetrace

    def last_text(node: ast.expr) -> str | None:
        if isinstance(node, ast.BinOp):  # "..." + "...": its right-hand part
            return last_text(node.right)
        if isinstance(node, ast.JoinedStr):
            node = node.values[-1]
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            return node.value
        return None  # (a name, a call, or an f-string ending in a field)

    ending = []
    for path in sorted(Path(gatetrace.__file__).parent.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if not (isinstance(node, ast.Call) and node.args):
                continue
            name = getattr(node.func, "id", getattr(node.func, "attr", ""))
            text = last_text(node.args[0]) if name.endswith("Error") else None
            if text is not None and text.endswith("."):
                ending.append(f"{path.name}:{node.lineno}")
    assert ending == []
