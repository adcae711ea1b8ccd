"""The learned surrogate: symmetry maps, training on a small library, use as a wind source."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gatetrace.errors import GatetraceError
from gatetrace.wind.field import FieldWind
from gatetrace.wind.library import FieldLibrary
from gatetrace.wind.schedule import WindScheduleConfig
from gatetrace.wind.surrogate import (
    SurrogateConfig,
    _transform,
    predict_fields,
    surrogate_library,
    train_surrogate,
)
from test_wind_field import box_city, small_library


@pytest.fixture(scope="module")
def library() -> FieldLibrary:
    return small_library()


def test_symmetry_maps_compose_to_identity() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(6, 8, 8)).astype(np.float32)
    y = rng.normal(size=(3 * 2, 8, 8)).astype(np.float32)
    a, b = x, y
    for _ in range(4):
        a, b = _transform(a, b, 1, False, 2)
    np.testing.assert_allclose(a, x)
    np.testing.assert_allclose(b, y)
    a, b = _transform(*_transform(x, y, 0, True, 2), 0, True, 2)
    np.testing.assert_allclose(a, x)
    # A quarter turn maps a wind towards east (u > 0) onto a wind towards north (v > 0).
    x[-2], x[-1] = 1.0, 0.0
    y[:2], y[2:] = 1.0, 0.0
    a, b = _transform(x, y, 1, False, 2)
    assert np.allclose(a[-2], 0.0) and np.allclose(a[-1], 1.0)
    assert np.allclose(b[:2], 0.0) and np.allclose(b[2:4], 1.0)


def test_train_report_and_use_as_wind(library: FieldLibrary, tmp_path: Path) -> None:
    cfg = SurrogateConfig(width=8, epochs=25, batch=8, holdout_every=4)
    losses: list[float] = []
    path = tmp_path / "sur.pt"
    rep = train_surrogate(library, cfg, path, log=lambda e, loss: losses.append(loss))
    assert losses[-1] < 0.5 * losses[0]
    assert [h["angle_deg"] for h in rep["held_out"]] == [45.0, 225.0]
    for h in rep["held_out"]:
        assert np.isfinite(h["surrogate_rel_rmse"]) and h["surrogate_rel_rmse"] > 0
        assert 0 < h["blend_rel_rmse"] < 1
    assert rep["inference_s_one_direction"] > 0
    fields, _ = predict_fields(path, np.array([0.0, 10.0]))
    assert fields.shape == (2, *library.mean.shape[1:])
    assert np.all(fields[:, :, library.solid.astype(bool)] == 0)
    lib = surrogate_library(box_city(), path, 8)
    from gatetrace.city import build_grid

    grid = build_grid(box_city(), 2.0)
    model = FieldWind(lib, grid.height, grid.res, 2, WindScheduleConfig(), 60.0)
    model.reset(np.arange(2), np.arange(2, dtype=np.uint64))
    out = np.zeros((2, 3))
    model.sample(np.array([[30.0, 30.0, 30.0]] * 2), np.zeros(2), out, np.zeros((2, 3)),
                 np.zeros(2, np.int64), np.zeros(2), np.zeros(2, np.int64))  # fmt: skip
    assert np.all(np.isfinite(out))


def test_surrogate_wind_refuses_the_field_winds_library_options(
    library: FieldLibrary, tmp_path: Path
) -> None:
    from gatetrace.wind.factory import make_wind_model

    path = tmp_path / "sur.pt"
    train_surrogate(library, SurrogateConfig(width=4, depth=1, epochs=1), path)

    def make(**opts):
        return make_wind_model("surrogate", city=box_city(), num_envs=1, horizon_s=60.0,
                               schedule=WindScheduleConfig(),
                               options={"model": str(path), **opts})  # fmt: skip

    # each was ignored without a word: the fields come from the model
    for opts in ({"library": str(tmp_path / "lib.npz")}, {"build_if_missing": False}):
        with pytest.raises(GatetraceError, match=r"option \['\w+'\] is the field wind's"):
            make(**opts)
    with pytest.raises(GatetraceError, match=r"resolution of 10\.0 m, not the 5\.0 m"):
        make(resolution=5.0)
    assert make(resolution=10.0).dx == library.dx  # the model's own spacing may be named
    with pytest.raises(GatetraceError, match="option resolution must be a number"):
        make(resolution="5")


def test_surrogate_needs_a_model_and_the_right_city(library: FieldLibrary, tmp_path: Path) -> None:
    from gatetrace.city import small_city

    with pytest.raises(GatetraceError, match="model"):
        surrogate_library(box_city(), None)
    path = tmp_path / "sur.pt"
    train_surrogate(library, SurrogateConfig(width=4, epochs=1), path)
    with pytest.raises(
        GatetraceError, match=r"trained for city 'wind-test-box' .*, not for 'small'"
    ):
        surrogate_library(small_city(), path, 8)


def test_evaluate_saved_surrogate_on_unseen_directions(library: FieldLibrary, tmp_path: Path):
    from gatetrace.wind.surrogate import evaluate_surrogate

    even = FieldLibrary(
        library.mean[::2], library.rms[::2], library.solid, library.angles_deg[::2], library.meta
    )
    path = tmp_path / "sur.pt"
    train_surrogate(even, SurrogateConfig(width=4, epochs=2, holdout_every=0), path)
    rep = evaluate_surrogate(path, library)
    assert [h["angle_deg"] for h in rep["held_out"]] == [45.0, 135.0, 225.0, 315.0]
    assert all(np.isfinite(h["surrogate_rel_rmse"]) for h in rep["held_out"])


def test_normalised_model_reloads_with_the_same_predictions(
    library: FieldLibrary, tmp_path: Path
) -> None:
    from gatetrace.wind.surrogate import evaluate_surrogate

    path = tmp_path / "sur.pt"
    rep = train_surrogate(library, SurrogateConfig(width=8, epochs=2, norm=True), path)
    again = evaluate_surrogate(path, library)  # rebuilt from the file: needs the norm layers
    for h, g in zip(rep["held_out"], again["held_out"], strict=True):
        assert g["angle_deg"] == h["angle_deg"]
        assert g["surrogate_rel_rmse"] == pytest.approx(h["surrogate_rel_rmse"], rel=1e-4)


def test_a_foreign_or_pickled_model_file_is_refused(tmp_path: Path) -> None:
    from fractions import Fraction

    import torch

    bad = tmp_path / "pickled.pt"
    torch.save({"info": Fraction(1, 3)}, bad)  # an arbitrary object: never unpickled
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a model")
    for path in (bad, junk):
        with pytest.raises(GatetraceError, match="cannot read the wind surrogate"):
            predict_fields(path, np.array([0.0]))
    # a missing model or a folder is named as such (it read "[Errno 2] No such file or …")
    with pytest.raises(GatetraceError, match=r"wind surrogate .*missing.pt does not exist \(make"):
        predict_fields(tmp_path / "missing.pt", np.array([0.0]))
    with pytest.raises(GatetraceError, match=r"wind surrogate .* is a folder, not a file \(make"):
        predict_fields(tmp_path, np.array([0.0]))
    other = tmp_path / "tensors.pt"
    torch.save({"weight": torch.zeros(2)}, other)  # plain tensors, but not a surrogate's
    with pytest.raises(GatetraceError, match="not a surrogate model: no info, state, solid"):
        predict_fields(other, np.array([0.0]))


def test_a_diverged_training_writes_no_model(library: FieldLibrary, tmp_path: Path) -> None:
    out = tmp_path / "sur.pt"
    # NaN after the first steps (the plain network: group normalisation holds it longer)
    cfg = SurrogateConfig(width=4, depth=1, epochs=3, lr=1e6, norm=False, canonical=False)
    with pytest.raises(GatetraceError, match="diverged: the loss of epoch 1 is nan"):
        train_surrogate(library, cfg, out, checkpoint_every_s=0)
    assert not out.exists() and not Path(f"{out}.partial").exists()


def test_a_zip_archive_of_another_kind_is_named_as_such(library: FieldLibrary, tmp_path: Path):
    # an .npz (a wind library) is a zip archive too; torch's message was its C++ check
    # ("[enforce fail at inline_container.cc:…] file in archive is not in a subdirectory")
    path = tmp_path / "lib.pt"
    library.save(path)
    with pytest.raises(GatetraceError, match=r"a zip archive, but not one that torch.save writes"):
        predict_fields(path, np.array([0.0]))


def test_a_model_or_partial_cut_short_is_named_damaged(library: FieldLibrary, tmp_path: Path):
    path = tmp_path / "sur.pt"
    train_surrogate(library, SurrogateConfig(width=4, depth=1, epochs=1), path)
    whole = path.read_bytes()
    cut = tmp_path / "cut.pt"
    for keep in (0.5, 0.99):  # were '[Errno 22] Invalid argument' and 'negative seek value'
        cut.write_bytes(whole[: int(keep * len(whole))])
        with pytest.raises(GatetraceError, match=r"wind surrogate \S+: damaged or cut short"):
            predict_fields(cut, np.array([0.0]))

    def stop(epoch: int, loss: float) -> None:
        if epoch == 1:  # after the first epoch's checkpoint
            raise _Stop

    out = tmp_path / "s.pt"
    cfg = SurrogateConfig(width=4, depth=1, epochs=3)
    with pytest.raises(_Stop):
        train_surrogate(library, cfg, out, log=stop, checkpoint_every_s=0)
    partial = Path(f"{out}.partial")
    partial.write_bytes(partial.read_bytes()[:-100])
    with pytest.raises(GatetraceError, match=r"cannot resume from \S+: damaged or cut short"):
        train_surrogate(library, cfg, out)


def test_a_model_of_another_version_or_diverged_is_one_error(
    library: FieldLibrary, tmp_path: Path
) -> None:
    import json

    import torch

    from gatetrace.wind.factory import make_wind_model

    path = tmp_path / "sur.pt"
    train_surrogate(library, SurrogateConfig(width=4, depth=1, epochs=1), path)
    blob = torch.load(path, weights_only=True)
    info = json.loads(blob["info"])
    # the weights of another network under the same format (as a model of another version)
    other = {**info, "config": {**info["config"], "width": 8}, "package_version": "0.0.9"}
    wider = tmp_path / "wider.pt"
    torch.save({**blob, "info": json.dumps(other)}, wider)
    with pytest.raises(
        GatetraceError, match=r"weights do not fit the network .* by gatetrace 0.0.9"
    ):
        predict_fields(wider, np.array([0.0]))
    with pytest.raises(GatetraceError, match="weights do not fit the network"):
        make_wind_model("surrogate", city=box_city(), num_envs=1, schedule=WindScheduleConfig(),
                        horizon_s=60.0, options={"model": str(wider)})  # fmt: skip
    nan = tmp_path / "nan.pt"  # a diverged training's (as written before it was refused)
    state = {k: torch.full_like(v, float("nan")) if v.is_floating_point() else v
             for k, v in blob["state"].items()}  # fmt: skip
    torch.save({**blob, "state": state}, nan)
    with pytest.raises(GatetraceError, match="holds NaN or infinite weights"):
        make_wind_model("surrogate", city=box_city(), num_envs=1, schedule=WindScheduleConfig(),
                        horizon_s=60.0, options={"model": str(nan)})  # fmt: skip
    from gatetrace.wind.surrogate import evaluate_surrogate

    with pytest.raises(GatetraceError, match="holds NaN or infinite weights"):
        evaluate_surrogate(nan, library)  # its report was NaN throughout
    # another version's solver settings: the field wind's SolverConfig(**...) was a TypeError
    older = {**info, "meta": {**info["meta"], "solver": {**info["meta"]["solver"], "knob": 1}}}
    old = tmp_path / "old.pt"
    torch.save({**blob, "info": json.dumps(older)}, old)
    with pytest.raises(GatetraceError, match="no usable field library: its solver settings"):
        make_wind_model("surrogate", city=box_city(), num_envs=1, schedule=WindScheduleConfig(),
                        horizon_s=60.0, options={"model": str(old)})  # fmt: skip
    bare = tmp_path / "bare.pt"
    torch.save({**blob, "info": json.dumps({k: v for k, v in info.items() if k != "config"})}, bare)
    with pytest.raises(
        GatetraceError, match=r"cannot read the wind surrogate .*: its info has no config"
    ):
        predict_fields(bare, np.array([0.0]))


def test_deeper_unet_keeps_the_grid_and_depth_is_checked(library: FieldLibrary) -> None:
    from gatetrace.wind.surrogate import _inputs, _net

    for depth in (1, 3):
        x = _inputs(library.solid, np.radians([0.0, 30.0]), depth)
        assert x.shape[-1] % 2**depth == 0 and x.shape[-1] >= library.solid.shape[0]
        import torch

        for norm in (False, True):
            y = _net(x.shape[1], 6, 4, depth, norm)(torch.from_numpy(x))
            assert y.shape == (2, 6, *x.shape[-2:])
    with pytest.raises(GatetraceError, match="depth"):
        SurrogateConfig(depth=0).validate()
    for name, value in (("width", 3), ("epochs", 0), ("batch", 0), ("lr", float("nan"))):
        with pytest.raises(GatetraceError, match=f"surrogate {name} must be .*, got {value}"):
            SurrogateConfig(**{name: value}).validate()


def test_settings_of_numpy_numbers_train_and_of_the_wrong_kind_are_one_error(
    library: FieldLibrary, tmp_path: Path
) -> None:
    # a np.int64 epoch count was json's 'not JSON serializable' TypeError (the training key)
    cfg = SurrogateConfig(width=np.int64(4), depth=1, epochs=np.int64(1), lr=np.float32(2e-3))
    assert type(cfg.epochs) is int and type(cfg.lr) is float
    rep = train_surrogate(library, cfg, tmp_path / "s.pt")
    assert rep["config"]["epochs"] == 1
    for name, value, want in (("epochs", 1.5, "an integer or null"), ("width", "4", "an integer"),
                              ("steps", 2.5, "an integer or null"),
                              ("norm", "yes", "true or false")):  # fmt: skip
        with pytest.raises(GatetraceError, match=f"surrogate {name} must be {want}, got"):
            SurrogateConfig(**{name: value})


@settings(max_examples=25, deadline=None)
@given(
    angles=st.lists(st.floats(0.0, 360.0), min_size=1, max_size=4),
    profile=st.lists(st.floats(-1.0, 2.0), min_size=3, max_size=3),
)
def test_along_wind_profile_recovers_the_baseline(angles: list[float], profile: list[float]):
    """The mean along-wind profile of the baseline field is the profile it was made from."""
    from gatetrace.wind.surrogate import _along_wind_profile, _baseline, _features, _inputs

    solid = np.zeros((8, 8, 4), np.uint8)
    solid[:, :, 0] = 1
    solid[2:4, 2:4, 1:3] = 1  # a building: its nodes are left out of the means
    x = _inputs(solid, np.radians(angles), 1)
    prof = np.asarray(profile, np.float32)
    y = _baseline(x, prof)
    np.testing.assert_allclose(_along_wind_profile(x, y), prof, atol=1e-5)
    f = _features(x, True)
    assert f.shape[1] == x.shape[1] + 4 * 3 + 2
    np.testing.assert_array_equal(_features(x, False), x)


def _cli_files(library: FieldLibrary, tmp_path: Path) -> tuple[Path, Path]:
    """The library and its city (``City.to_dict`` JSON) as files, for the wind commands."""
    import json

    lib, city = tmp_path / "lib.npz", tmp_path / "city.json"
    library.save(lib)
    city.write_text(json.dumps(box_city().to_dict()))
    return lib, city


def test_train_surrogate_command_without_held_out_directions(
    library: FieldLibrary, tmp_path: Path, capsys
) -> None:

    from gatetrace.cli import main

    lib, city = _cli_files(library, tmp_path)
    out = tmp_path / "s.pt"
    argv = ["wind", "train-surrogate", "--city-file", str(city), "--library", str(lib),
            "--epochs", "1", "--width", "4", "--depth", "1", "--holdout-every", "0",
            "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    assert "no direction held out" in capsys.readouterr().out and out.is_file()


class _Stop(Exception):
    pass


def test_an_interrupted_training_resumes_to_the_uninterrupted_result(
    library: FieldLibrary, tmp_path: Path
) -> None:
    import torch

    from gatetrace.wind.surrogate import load_model

    cfg = SurrogateConfig(width=4, depth=1, epochs=5, batch=8)
    whole = tmp_path / "whole.pt"
    ref = train_surrogate(library, cfg, whole, checkpoint_every_s=0)
    assert not Path(f"{whole}.partial").exists()  # removed once the model is written

    def stop_after_epoch_2(epoch: int, loss: float) -> None:
        if epoch == 2:
            raise _Stop

    cut = tmp_path / "cut.pt"
    with pytest.raises(_Stop):
        train_surrogate(library, cfg, cut, log=stop_after_epoch_2, checkpoint_every_s=0)
    assert Path(f"{cut}.partial").is_file() and not cut.exists()
    said: list[str] = []
    seen: list[int] = []
    rep = train_surrogate(library, cfg, cut, log=lambda e, _: seen.append(e), say=said.append,
                          checkpoint_every_s=0)  # fmt: skip
    assert seen == [2, 3, 4] and "after epoch 2 of 5" in said[0]
    assert rep["resumed_after_epoch"] == 2 and not Path(f"{cut}.partial").exists()
    assert rep["final_loss"] == ref["final_loss"]
    for h, g in zip(ref["held_out"], rep["held_out"], strict=True):
        assert g["surrogate_rel_rmse"] == h["surrogate_rel_rmse"]
    a, b = load_model(whole)["state"], load_model(cut)["state"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_partial_training_of_other_settings_or_damaged_is_refused(
    library: FieldLibrary, tmp_path: Path
) -> None:
    def stop(epoch: int, loss: float) -> None:
        if epoch == 1:  # after the first epoch's checkpoint
            raise _Stop

    out = tmp_path / "s.pt"
    with pytest.raises(_Stop):
        train_surrogate(library, SurrogateConfig(width=4, depth=1, epochs=3), out, log=stop,
                        checkpoint_every_s=0)  # fmt: skip
    partial = Path(f"{out}.partial")
    # the first setting that differs is named with both values (it said "of other settings,
    # another library or another gatetrace version", and left which to guess)
    with pytest.raises(GatetraceError) as err:
        train_surrogate(library, SurrogateConfig(width=8, depth=1, epochs=3), out)
    assert f"{partial} holds an unfinished surrogate training of other settings: width 4 " in (
        str(err.value)
    )
    assert "width 4 there, 8 here; remove it" in str(err.value)
    # the thread count is not a setting of the result: the training resumes with another
    rep = train_surrogate(library, SurrogateConfig(width=4, depth=1, epochs=3, threads=2), out)
    assert rep["resumed_after_epoch"] == 1 and out.is_file()
    partial.write_bytes(b"damaged")
    with pytest.raises(GatetraceError, match="cannot resume from") as err:
        train_surrogate(library, SurrogateConfig(width=4, depth=1, epochs=3), out)
    assert "damaged or cut short" in str(err.value) and "remove it" in str(err.value)
    partial.write_bytes(b"")  # an empty file: its reason is named, not left blank
    with pytest.raises(GatetraceError, match=r"cannot resume from \S+: \w+"):
        train_surrogate(library, SurrogateConfig(width=4, depth=1, epochs=3), out)
    # the right key but weights of another network (as a changed network of the same version)
    import torch

    from gatetrace.wind.surrogate import _training_key, _training_record

    cfg = SurrogateConfig(width=4, depth=1, epochs=3)
    key = _training_key(_training_record(cfg, library, (), 12))  # (12 canonical samples)
    torch.save({"key": key, "net": {"w": torch.zeros(2)}, "opt": {},
                "sched": {}, "gen": torch.Generator().get_state(), "epoch": 1,
                "losses": torch.zeros(1), "train_s": 1.0}, partial)  # fmt: skip
    with pytest.raises(GatetraceError, match="its state does not fit this training"):
        train_surrogate(library, cfg, out)


def test_the_training_device_is_checked(library: FieldLibrary) -> None:
    import torch

    with pytest.raises(GatetraceError, match="surrogate device must be"):
        SurrogateConfig(device="gpu").validate()
    if not torch.cuda.is_available():
        with pytest.raises(GatetraceError, match="is not available here"):
            train_surrogate(library, SurrogateConfig(width=4, epochs=1, device="cuda"))
    rep = train_surrogate(library, SurrogateConfig(width=4, depth=1, epochs=1, device="auto"))
    assert rep["device"] == ("cuda" if torch.cuda.is_available() else "cpu")


def test_train_surrogate_command_resumes_and_checks_the_device(
    library: FieldLibrary, tmp_path: Path, capsys
) -> None:

    from gatetrace.cli import main

    lib, city = _cli_files(library, tmp_path)
    out = tmp_path / "s.pt"
    argv = ["wind", "train-surrogate", "--city-file", str(city), "--library", str(lib),
            "--epochs", "3", "--width", "4", "--depth", "1", "--out", str(out)]  # fmt: skip
    assert main([*argv, "--device", "tpu"]) == 2
    assert "surrogate device must be 'cpu', 'cuda'" in capsys.readouterr().err
    import torch

    if not torch.cuda.is_available():  # refused before the library is read (here: a missing one)
        missing = [a if a != str(lib) else str(tmp_path / "none.npz") for a in argv]
        assert main([*missing, "--device", "cuda"]) == 2
        assert "surrogate device 'cuda' is not available here" in capsys.readouterr().err
    assert not out.exists() and not Path(f"{out}.partial").exists()

    def stop(epoch: int, loss: float) -> None:
        if epoch == 1:
            raise _Stop

    cfg = SurrogateConfig(epochs=3, width=4, depth=1)  # the command's settings
    with pytest.raises(_Stop):
        train_surrogate(library, cfg, out, log=stop, checkpoint_every_s=0)
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert f"resuming from {out}.partial after epoch 1 of 3" in text
    assert "training on 12 samples: 6 steps, 3 epochs of 2" in text  # (canonical: 12 images)
    assert "trained 6 steps: final loss" in text
    assert out.is_file() and not Path(f"{out}.partial").exists()


def _mirrored(library: FieldLibrary) -> FieldLibrary:
    """The library's city mirrored x → −x with its fields (so: another city, the same lattice)."""
    mean = library.mean[:, :, ::-1].copy()
    mean[:, 0] = -mean[:, 0]
    angles = (180.0 - library.angles_deg) % 360.0
    order = np.argsort(angles)
    meta = {**library.meta, "city_digest": "mirrored", "key": "mirrored-key"}
    return FieldLibrary(mean[order], library.rms[order][:, ::-1].copy(),
                        library.solid[::-1].copy(), angles[order], meta)  # fmt: skip


def test_more_cities_join_the_training_data(library: FieldLibrary, tmp_path: Path) -> None:
    other = _mirrored(library)
    cfg = SurrogateConfig(width=4, depth=1, epochs=1, holdout_every=4, canonical=False)
    alone = train_surrogate(library, cfg)
    both = train_surrogate(library, cfg, more=[other])
    # all of the other city's directions join, in their 8 images; the held-out ones stay
    assert both["samples"] == alone["samples"] + 8 * other.num_directions
    assert [h["angle_deg"] for h in both["held_out"]] == [h["angle_deg"] for h in alone["held_out"]]
    assert both["more_libraries"][0]["city_digest"] == "mirrored"

    # a resume must have the same data: an unfinished training without it is not resumed
    def stop(epoch: int, loss: float) -> None:
        raise _Stop

    out = tmp_path / "s.pt"
    cfg3 = SurrogateConfig(width=4, depth=1, epochs=3)
    with pytest.raises(_Stop):
        train_surrogate(library, cfg3, out, log=lambda e, _: stop(e, _) if e == 1 else None,
                        checkpoint_every_s=0)  # fmt: skip
    with pytest.raises(GatetraceError, match=r"other --more-library libraries \(0 there, 1 here"):
        train_surrogate(library, cfg3, out, more=[other])
    coarse = FieldLibrary(library.mean[:, :, ::2, ::2], library.rms[:, ::2, ::2],
                          library.solid[::2, ::2], library.angles_deg,
                          {**other.meta, "dx": 2 * library.dx})  # fmt: skip
    with pytest.raises(GatetraceError, match="must share the lattice"):
        train_surrogate(library, cfg, more=[coarse])
    with pytest.raises(GatetraceError, match="must be of a city not yet in the data"):
        train_surrogate(library, cfg, more=[library])
    with pytest.raises(GatetraceError, match="must be of a city not yet in the data"):
        train_surrogate(library, cfg, more=[other, other])  # one city twice
    bare = FieldLibrary(other.mean, other.rms, other.solid, other.angles_deg,
                        {k: v for k, v in other.meta.items() if k != "dx"})  # fmt: skip
    with pytest.raises(GatetraceError, match="has no spacing 'dx' or 'city_digest'"):
        train_surrogate(library, cfg, more=[bare])
    solver = {**other.meta["solver"], "u_top": 0.04, "tol": 0.01}  # tol: when it stops only
    faster = FieldLibrary(other.mean, other.rms, other.solid, other.angles_deg,
                          {**other.meta, "solver": solver})  # fmt: skip
    with pytest.raises(GatetraceError, match=r"same physics; it differs in u_top \("):
        train_surrogate(library, cfg, more=[faster])
    looser = FieldLibrary(
        other.mean,
        other.rms,
        other.solid,
        other.angles_deg,
        {**other.meta, "solver": {**other.meta["solver"], "tol": 0.01}},
    )
    assert train_surrogate(library, cfg, more=[looser])["samples"] == both["samples"]


def test_train_surrogate_command_takes_more_libraries(
    library: FieldLibrary, tmp_path: Path
) -> None:
    import json

    from gatetrace.cli import main

    lib, city = _cli_files(library, tmp_path)
    more = tmp_path / "more.npz"
    _mirrored(library).save(more)
    argv = ["wind", "train-surrogate", "--city-file", str(city), "--library", str(lib),
            "--epochs", "1", "--width", "4", "--depth", "1", "--out", str(tmp_path / "s.pt"),
            "--more-library", str(more), "--report", str(tmp_path / "r.json")]  # fmt: skip
    assert main(argv) == 0
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["more_libraries"][0]["directions"] == library.num_directions
    assert main([*argv[:-4], "--more-library", str(tmp_path / "none.npz")]) == 2


def test_evaluate_on_a_new_city_predicts_on_its_buildings(
    library: FieldLibrary, tmp_path: Path
) -> None:
    from gatetrace.wind.surrogate import evaluate_surrogate

    other = _mirrored(library)
    path = tmp_path / "s.pt"
    train_surrogate(library, SurrogateConfig(width=4, depth=1, epochs=2), path)
    rep = evaluate_surrogate(path, other)
    assert rep["new_city"] and len(rep["held_out"]) == other.num_directions
    assert all(h["blend_rel_rmse"] is None for h in rep["held_out"])
    assert rep["mean_blend_rel_rmse"] is None
    # predicted on the other city's buildings: zero inside them, and not its own city's field
    got, _ = predict_fields(path, other.angles_deg[:1], other.solid)
    own, _ = predict_fields(path, other.angles_deg[:1])
    assert np.all(got[:, :, other.solid.astype(bool)] == 0) and not np.allclose(got, own)
    first = rep["held_out"][0]["surrogate_rel_rmse"]
    fl = (other.solid == 0) & (other.z_levels() <= 60.96 + other.dx)[None, None, :]
    want = np.linalg.norm(got[0][:, fl] - other.mean[0][:, fl]) / np.linalg.norm(
        other.mean[0][:, fl]
    )
    assert first == pytest.approx(want, rel=1e-5)
    # the along-wind profile alone, for reference: p[k] (cos θ, sin θ, 0) on level k
    from gatetrace.wind.surrogate import load_model

    p = np.asarray(load_model(path)["profile"])
    th = np.radians(other.angles_deg[0])
    base = np.zeros_like(other.mean[0])
    base[0, :, :, 1:] = p * np.cos(th)
    base[1, :, :, 1:] = p * np.sin(th)
    want = np.linalg.norm(base[:, fl] - other.mean[0][:, fl]) / np.linalg.norm(other.mean[0][:, fl])
    assert rep["profile_rel_rmse"][0] == pytest.approx(want, rel=1e-5)
    assert len(rep["profile_rel_rmse"]) == other.num_directions
    with pytest.raises(GatetraceError, match="predicts on a lattice of"):
        predict_fields(path, other.angles_deg[:1], other.solid[::2])
    # a library of another lattice is refused, of the model's own city too (same digest)
    for city_lib in (other, library):
        coarse = FieldLibrary(city_lib.mean[:, :, ::2, ::2], city_lib.rms[:, ::2, ::2],
                              city_lib.solid[::2, ::2], city_lib.angles_deg,
                              {**city_lib.meta, "dx": 2 * city_lib.dx})  # fmt: skip
        with pytest.raises(GatetraceError, match="must share the lattice"):
            evaluate_surrogate(path, coarse)
    same_count = FieldLibrary(other.mean, other.rms, other.solid, other.angles_deg,
                              {**other.meta, "dx": 2 * other.dx})  # fmt: skip
    with pytest.raises(GatetraceError, match="must share the lattice"):
        evaluate_surrogate(path, same_count)
    # a city that was training data has nothing held out
    seen = tmp_path / "seen.pt"
    train_surrogate(library, SurrogateConfig(width=4, depth=1, epochs=1), seen, more=[other])
    with pytest.raises(GatetraceError, match="trained on every direction of this city"):
        evaluate_surrogate(seen, other)


def test_blending_takes_the_neighbours_by_angle(library: FieldLibrary, tmp_path: Path) -> None:
    from gatetrace.wind.surrogate import evaluate_surrogate

    path = tmp_path / "s.pt"
    train_surrogate(library, SurrogateConfig(width=4, depth=1, epochs=1), path)
    order = np.random.default_rng(0).permutation(library.num_directions)
    shuffled = FieldLibrary(library.mean[order], library.rms[order], library.solid,
                            library.angles_deg[order], library.meta)  # fmt: skip
    a, b = evaluate_surrogate(path, library), evaluate_surrogate(path, shuffled)
    by_angle = {h["angle_deg"]: h for h in b["held_out"]}
    for h in a["held_out"]:
        g = by_angle[h["angle_deg"]]
        assert g["blend_rel_rmse"] == pytest.approx(h["blend_rel_rmse"], rel=1e-6)
        assert g["surrogate_rel_rmse"] == pytest.approx(h["surrogate_rel_rmse"], rel=1e-5)


def test_evaluate_surrogate_command(library: FieldLibrary, tmp_path: Path, capsys) -> None:
    import json

    from gatetrace.cli import main

    lib, city = _cli_files(library, tmp_path)
    model = tmp_path / "s.pt"
    train_surrogate(library, SurrogateConfig(width=4, depth=1, epochs=1), model)
    argv = ["wind", "evaluate-surrogate", "--model", str(model), "--city-file", str(city),
            "--library", str(lib), "--report", str(tmp_path / "r.json")]  # fmt: skip
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "held-out 45°" in out and "mean rel. RMSE on its own city" in out
    assert out.strip().endswith("(2 directions)")
    assert json.loads((tmp_path / "r.json").read_text())["new_city"] is False
    one = tmp_path / "one.pt"  # one direction held out: "(1 direction)", not "(1 directions)"
    train_surrogate(library, SurrogateConfig(width=4, depth=1, epochs=1, holdout_every=8), one)
    assert main([*argv[:3], str(one), *argv[4:-2]]) == 0
    assert capsys.readouterr().out.strip().endswith("(1 direction)")
    assert main([*argv[:2], "--model", str(tmp_path / "none.pt"), *argv[4:]]) == 2
    assert "none.pt does not exist (make one with `gatetrace wind" in capsys.readouterr().err


@pytest.mark.parametrize(("direction", "altitude"), [(22.5, 55.0), (0.0, 40.0)])
def test_wind_show_zones_are_those_the_field_wind_uses_at_ties(
    library: FieldLibrary, tmp_path: Path, direction: float, altitude: float
) -> None:
    """Halfway between two library directions (22.5°) or two node levels (40 m at 10 m), the
    picture's zones were those of Python's round() (0°, 35 m), not the field wind's (45°, 45 m)."""
    from gatetrace.city import build_grid
    from gatetrace.wind.plot import plot_field

    grid = build_grid(box_city(), 2.0)
    stats = plot_field(library, direction, altitude, tmp_path / "w.png", grid.height, grid.res,
                       zone_factor=0.9)  # fmt: skip
    sched = WindScheduleConfig(mode="fixed", speed_mps=1.0, random_initial=False,
                               random_direction=False, direction_deg=direction)  # fmt: skip
    wind = FieldWind(library, grid.height, grid.res, 1, sched, 60.0, zone_factor=0.9)
    wind.reset(np.arange(1), np.zeros(1, np.uint64))
    gx, gy = np.meshgrid(library.xy_nodes(), library.xy_nodes(), indexing="ij")
    pos = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, altitude)])
    m = len(pos)
    zone = np.zeros(m, np.int64)
    wind.sample(pos, np.zeros(m), np.zeros((m, 3)), np.zeros((m, 3)), zone, np.zeros(m),
                np.zeros(m, np.int64), env_ids=np.zeros(m, np.int64))  # fmt: skip
    level = int(altitude / library.dx + 1.0)  # the node level nearest the altitude, tie up
    free = (library.solid[:, :, level] == 0).ravel()
    assert stats["zone_share"] == pytest.approx(float((zone[free] >= 0).mean()))


def test_surrogate_commands_refuse_an_output_that_is_an_input(
    library: FieldLibrary, tmp_path: Path, capsys
) -> None:
    from gatetrace.cli import main

    lib, city = _cli_files(library, tmp_path)
    before = lib.read_bytes()
    model = tmp_path / "s.pt"
    common = ["--city-file", str(city), "--library", str(lib)]
    train = ["wind", "train-surrogate", *common, "--epochs", "1", "--width", "4", "--depth", "1"]
    # the model written over the solver library, the report over the model
    assert main([*train, "--out", str(lib)]) == 2
    assert "--library and --out name the same file" in capsys.readouterr().err
    assert main([*train, "--out", str(model), "--report", str(model)]) == 2
    assert "--out and --report name the same file" in capsys.readouterr().err
    assert lib.read_bytes() == before and not model.exists()
    train_surrogate(library, SurrogateConfig(width=4, depth=1, epochs=1), model)
    saved = model.read_bytes()
    evaluate = ["wind", "evaluate-surrogate", "--model", str(model), *common]
    assert main([*evaluate, "--report", str(model)]) == 2
    assert "--model and --report name the same file" in capsys.readouterr().err
    assert main([*evaluate, "--report", str(lib)]) == 2
    assert model.read_bytes() == saved and lib.read_bytes() == before


def test_a_second_training_of_the_same_output_is_refused_and_a_killed_one_resumes(
    library: FieldLibrary, tmp_path: Path, capsys
) -> None:
    """Two trainings of one ``--out`` shared its ``.partial``: both resumed it and wrote their
    checkpoints and models over each other's. The second is refused, naming the output and
    the process that holds it; once that one is killed (kill -9) no lock is left, and the
    training resumes from the state it saved, to the uninterrupted result."""
    import os
    import signal
    import subprocess
    import sys
    import textwrap

    import gatetrace
    from gatetrace.cli import main

    if sys.platform == "win32":
        pytest.skip("trainings are locked by flock")
    lib, city = _cli_files(library, tmp_path)
    out = tmp_path / "s.pt"
    cfg = SurrogateConfig(width=4, depth=1, epochs=3)
    code = textwrap.dedent(f"""
        import time
        from gatetrace.wind.library import FieldLibrary
        from gatetrace.wind.surrogate import SurrogateConfig, train_surrogate

        def hang(epoch, loss):
            if epoch == 1:  # (after the first epoch's checkpoint)
                print("ready", flush=True)
                time.sleep(600)

        train_surrogate(FieldLibrary.load({str(lib)!r}), SurrogateConfig(width=4, depth=1,
                        epochs=3), {str(out)!r}, log=hang, checkpoint_every_s=0)
    """)
    src = str(Path(gatetrace.__file__).parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([src, os.environ.get("PYTHONPATH", "")])}
    child = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                             text=True)  # fmt: skip
    try:
        assert child.stdout.readline().strip() == "ready", f"the child ended ({child.wait()})"
        with pytest.raises(GatetraceError, match="being trained by another process now") as err:
            train_surrogate(library, cfg, out)
        assert f"surrogate {out} " in str(err.value)
        assert f"process {child.pid} holds its lock {out}.lock" in str(err.value)
        argv = ["wind", "train-surrogate", "--city-file", str(city), "--library", str(lib),
                "--epochs", "3", "--width", "4", "--depth", "1", "--out", str(out)]  # fmt: skip
        assert main(argv) == 2
        text = capsys.readouterr().err
        assert text.count("error:") == 1 and f"process {child.pid}" in text
        assert not out.exists() and Path(f"{out}.partial").is_file()  # (the holder's)
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
        child.stdout.close()
    said: list[str] = []
    rep = train_surrogate(library, cfg, out, say=said.append)
    assert rep["resumed_after_epoch"] == 1 and "after epoch 1 of 3" in said[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["city.json", "lib.npz", "s.pt"]
    whole = train_surrogate(library, cfg, tmp_path / "whole" / "w.pt")
    assert rep["final_loss"] == whole["final_loss"]


def test_a_training_that_stops_leaves_no_lock_and_nothing_unsaved(
    library: FieldLibrary, tmp_path: Path
) -> None:
    """Stopped (an error, Ctrl-C) before its first checkpoint: no lock file, and the folders
    made for the output gone; stopped after one: its ``.partial`` alone, which resumes."""
    out = tmp_path / "new" / "dir" / "s.pt"
    cfg = SurrogateConfig(width=4, depth=1, epochs=3)

    def stop(epoch: int, loss: float) -> None:
        if epoch == 1:
            raise _Stop

    with pytest.raises(_Stop):
        train_surrogate(library, cfg, out, log=stop)  # (no checkpoint due within a minute)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(_Stop):
        train_surrogate(library, cfg, out, log=stop, checkpoint_every_s=0)
    assert [p.name for p in out.parent.iterdir()] == ["s.pt.partial"]
    assert train_surrogate(library, cfg, out)["resumed_after_epoch"] == 1
    assert [p.name for p in out.parent.iterdir()] == ["s.pt"]


def test_a_training_whose_folder_another_training_removed_as_it_ended_takes_the_lock(
    tmp_path: Path, monkeypatch
) -> None:
    """Another training of the same ``out`` ended between this one's making of the folders and
    its opening of ``<out>.lock``, and removed the empty folder it had made: this one failed
    with "cannot write ….lock (No such file or directory)" instead of making it again."""
    import os

    from gatetrace import _io
    from gatetrace.wind.surrogate import _training

    pytest.importorskip("fcntl", reason="trainings are locked by flock")
    out = tmp_path / "new" / "s.pt"
    out.parent.mkdir()  # (the other training's)
    real = _io._make_folders
    calls: list[Path] = []

    def make(folder: Path) -> list[Path]:
        made = real(folder)
        calls.append(folder)
        if len(calls) == 1:
            folder.rmdir()  # (the other training ending: the folder it made goes, empty)
        return made

    monkeypatch.setattr(_io, "_make_folders", make)
    with _training(out):
        assert Path(f"{out}.lock").read_text() == f"{os.getpid()}\n"
    assert list(tmp_path.iterdir()) == []  # (its lock and the folder made again for it: gone)


def test_a_training_ending_leaves_a_lock_file_that_is_not_its_own(tmp_path: Path) -> None:
    """Its ``<out>.lock`` removed by hand meanwhile, and another training's made and held at
    the path: the first, ending, removed that one, so a third training was not refused."""
    import os

    from gatetrace.wind.surrogate import _training

    fcntl = pytest.importorskip("fcntl", reason="trainings are locked by flock")
    out = tmp_path / "s.pt"
    lock = Path(f"{out}.lock")
    held: list[int] = []
    try:
        with _training(out):
            lock.unlink()  # (by hand)
            held.append(os.open(lock, os.O_RDWR | os.O_CREAT))  # (the next training's)
            fcntl.flock(held[0], fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert lock.is_file()
        with pytest.raises(GatetraceError, match="being trained by another process now"):
            with _training(out):
                pass
    finally:
        for fd in held:
            os.close(fd)


def test_a_lock_path_that_is_a_folder_is_one_error_and_nothing_is_made(tmp_path: Path) -> None:
    from gatetrace.wind.surrogate import _training

    pytest.importorskip("fcntl", reason="trainings are locked by flock")
    out = tmp_path / "s.pt"
    Path(f"{out}.lock").mkdir()
    with pytest.raises(GatetraceError) as err:
        with _training(out):
            pytest.fail("trained with a folder at its lock's path")
    assert str(err.value) == f"cannot write {out}.lock (Is a directory)"
    assert [p.name for p in tmp_path.iterdir()] == ["s.pt.lock"]
    # a file in the way of the output's folder: refused as well, nothing made
    (tmp_path / "afile").write_text("keep")
    with pytest.raises(GatetraceError, match=r"cannot write .*afile/sub/s\.pt\.lock"):
        with _training(tmp_path / "afile" / "sub" / "s.pt"):
            pytest.fail("trained below a file")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "s.pt.lock"]


@pytest.mark.parametrize("has_units", [False, True])
def test_bfloat16_training_on_a_cpu_without_its_instructions_says_it_is_slower(
    tmp_path: Path, capsys, monkeypatch, has_units
) -> None:
    """Said once, before the library is read (here it is missing: the command's error follows),
    and only for bfloat16 on the CPU; train refuses bfloat16 there, this benchmarks it."""
    import gatetrace._device as device
    from gatetrace.cli import main

    monkeypatch.setattr(device, "cpu_has_bfloat16", lambda: has_units)
    argv = ["wind", "train-surrogate", "--city", "small", "--library", str(tmp_path / "no.npz"),
            "--out", str(tmp_path / "s.pt")]  # fmt: skip
    for precision, said in (("bfloat16", not has_units), ("float32", False)):
        assert main([*argv, "--precision", precision]) == 2
        lines = capsys.readouterr().err.splitlines()
        assert any("no bfloat16 matrix instructions" in line for line in lines) is said
        assert lines[-1].startswith("error:") and "no.npz" in lines[-1]
    assert not any(tmp_path.iterdir())


@given(st.floats(0.0, 360.0, exclude_max=True), st.booleans())
def test_canonical_images_turn_every_direction_into_the_sector(deg: float, edge: bool) -> None:
    from gatetrace.wind.surrogate import _canonical_images, _direction

    if edge:  # the sector's edges and their images, where two turns reach it
        deg = 45.0 * round(deg / 45.0) % 360.0
    th = np.radians(deg)
    images = _canonical_images(th)
    on_edge = abs(deg / 45.0 - round(deg / 45.0)) * 45.0 < 1e-6
    assert len(images) == (2 if on_edge else 1)
    assert _canonical_images(th, both=False) == images[:1]
    x = np.zeros((4, 4, 4), np.float32)
    x[-2], x[-1] = np.cos(th), np.sin(th)
    for k, flip in images:
        turned = np.degrees(_direction(_transform(x, None, k, flip, 2)[0]))
        assert -1e-4 <= turned <= 45.0 + 1e-4


@given(
    st.integers(0, 3), st.booleans(), st.integers(3, 8), st.integers(0, 4), st.integers(0, 2**31)
)
def test_a_turn_keeps_the_city_in_its_corner_and_turns_back(
    k: int, flip: bool, n: int, pad: int, seed: int
) -> None:
    from gatetrace.wind.surrogate import _home, _untransform

    rng = np.random.default_rng(seed)
    p = n + pad
    y = np.zeros((3 * 2, p, p), np.float32)
    y[:, :n, :n] = rng.normal(size=(6, n, n))
    _, turned = _transform(None, y, k, flip, 2)
    home = _home(turned, k, flip, False, n)
    assert not home[:, n:].any() and not home[:, :, n:].any()  # the padding after the city
    # the city in the corner is the turned city itself (turned without padding)
    _, alone = _transform(None, y[:, :n, :n], k, flip, 2)
    np.testing.assert_array_equal(home[:, :n, :n], alone)
    back = _home(_untransform(home, k, flip, 2), k, flip, True, n)
    np.testing.assert_array_equal(back, y)


def _turned_field(f: np.ndarray, k: int) -> np.ndarray:
    """A field ``[3, n, n, nz]`` turned k quarter turns counter-clockwise, vectors with it."""
    for _ in range(k):
        f = np.rot90(f, 1, axes=(1, 2)).copy()
        f[0], f[1] = -f[1], f[0].copy()
    return f


def test_a_canonical_surrogate_turns_with_the_city(library: FieldLibrary, tmp_path: Path) -> None:
    """Trained on each direction turned into 0–45°, the surrogate predicts for a turned or
    mirrored city the turned or mirrored field, exactly, also where the grid is padded (depth
    4: 24 cells padded to 32); the plain one does not."""
    from gatetrace.wind.surrogate import _pad

    n = library.solid.shape[0]
    assert _pad(n, 4) > n
    for canonical in (True, False):
        path = tmp_path / f"sur{canonical}.pt"
        rep = train_surrogate(
            library, SurrogateConfig(width=8, epochs=2, depth=4, canonical=canonical), path
        )
        # one sample per training direction, two on the sector's edges (0°, 90°, …)
        assert rep["samples"] == (12 if canonical else 48)
        worst = 0.0
        for deg in (10.0, 45.0, 100.0, 200.0, 330.0):
            (a,), _ = predict_fields(path, np.array([deg]))
            for k in (1, 2, 3):
                solid = np.rot90(library.solid, k, axes=(0, 1)).copy()
                (b,), _ = predict_fields(path, np.array([deg + 90.0 * k]), solid)
                worst = max(worst, float(np.abs(_turned_field(a, k) - b).max()))
            (c,), _ = predict_fields(path, np.array([180.0 - deg]), library.solid[::-1].copy())
            mirrored = a[:, ::-1].copy()
            mirrored[0] = -mirrored[0]
            worst = max(worst, float(np.abs(mirrored - c).max()))
        if canonical:
            assert worst < 1e-5 * float(np.abs(a).max())
        else:
            assert worst > 0.01


def test_train_surrogate_command_trains_a_canonical_model(
    library: FieldLibrary, tmp_path: Path
) -> None:
    from gatetrace.cli import main
    from gatetrace.wind.surrogate import load_model

    lib, city = _cli_files(library, tmp_path)
    for flag, samples in (("--canonical", 12), ("--no-canonical", 48)):
        out = tmp_path / f"s{flag}.pt"
        argv = ["wind", "train-surrogate", "--city-file", str(city), "--library", str(lib),
                "--epochs", "1", "--width", "4", "--depth", "1", flag,
                "--out", str(out)]  # fmt: skip
        assert main(argv) == 0
        blob = load_model(out)
        assert blob["config"]["canonical"] is (flag == "--canonical")
        assert blob["report"]["samples"] == samples


@given(steps=st.integers(1, 10_000), per_epoch=st.integers(1, 200))
def test_the_epoch_plan_makes_exactly_the_steps_asked(steps: int, per_epoch: int) -> None:
    from gatetrace.wind.surrogate import _epoch_plan

    plan = _epoch_plan(steps, per_epoch)
    assert sum(plan) == steps and all(1 <= n <= per_epoch for n in plan)
    assert all(n == per_epoch for n in plan[:-1])  # only the last pass stops part-way


def test_a_training_of_steps_makes_those_steps(library: FieldLibrary, tmp_path: Path) -> None:
    """Steps and epochs are two ways of giving one length: 4 steps on 12 samples in batches of
    8 are the 2 epochs of 2 steps, bit for bit; 5 steps add a third pass of one step. Neither
    given is the default step count; both are refused."""
    from gatetrace.wind.surrogate import DEFAULT_STEPS

    base = {"width": 4, "depth": 1, "holdout_every": 4}  # 12 canonical samples
    by_epochs = train_surrogate(library, SurrogateConfig(**base, epochs=2), tmp_path / "e.pt")
    by_steps = train_surrogate(library, SurrogateConfig(**base, steps=4), tmp_path / "s.pt")
    assert by_epochs["samples"] == 12 and by_epochs["steps"] == by_steps["steps"] == 4
    assert by_steps["final_loss"] == by_epochs["final_loss"]
    import torch

    from gatetrace.wind.surrogate import load_model

    a, b = load_model(tmp_path / "e.pt")["state"], load_model(tmp_path / "s.pt")["state"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    seen: list[int] = []
    five = train_surrogate(library, SurrogateConfig(**base, steps=5),
                           log=lambda e, _: seen.append(e))  # fmt: skip
    assert seen == [0, 1, 2] and five["steps"] == 5 and five["final_loss"] != by_steps["final_loss"]
    assert SurrogateConfig().total_steps(144) == DEFAULT_STEPS
    assert SurrogateConfig(epochs=3, batch=8).total_steps(17) == 9
    with pytest.raises(GatetraceError, match="as steps or as epochs, not both"):
        SurrogateConfig(steps=10, epochs=2).validate()
    with pytest.raises(GatetraceError, match="surrogate steps must be ≥ 1, got 0"):
        SurrogateConfig(steps=0).validate()


def test_train_surrogate_command_refuses_both_steps_and_epochs(
    library: FieldLibrary, tmp_path: Path, capsys
) -> None:
    from gatetrace.cli import main

    lib, city = _cli_files(library, tmp_path)
    out = tmp_path / "s.pt"
    argv = ["wind", "train-surrogate", "--city-file", str(city), "--library", str(lib),
            "--steps", "3", "--epochs", "2", "--width", "4", "--depth", "1",
            "--out", str(out)]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("error:") == 1 and "as steps or as epochs, not both" in err
    assert not out.exists() and not Path(f"{out}.partial").exists()


def test_a_training_resumes_from_the_partial_of_the_same_steps_given_otherwise(
    library: FieldLibrary, tmp_path: Path
) -> None:
    """2 epochs on 12 samples in batches of 8 are 4 steps: a training of ``steps=4`` resumes
    the ``.partial`` of one of ``epochs=2`` (it was refused as of other settings), to the
    uninterrupted result; 5 steps, whose last pass stops part-way, do not."""
    import torch

    from gatetrace.wind.surrogate import load_model

    base = {"width": 4, "depth": 1, "holdout_every": 4}  # 12 canonical samples
    ref = tmp_path / "ref.pt"
    train_surrogate(library, SurrogateConfig(**base, steps=4), ref)

    def stop_after_epoch_0(epoch: int, loss: float) -> None:
        if epoch == 1:
            raise _Stop

    cut = tmp_path / "cut.pt"
    with pytest.raises(_Stop):
        train_surrogate(library, SurrogateConfig(**base, epochs=2), cut, log=stop_after_epoch_0,
                        checkpoint_every_s=0)  # fmt: skip
    with pytest.raises(GatetraceError, match="of other settings: steps 4 there, 5 here;"):
        train_surrogate(library, SurrogateConfig(**base, steps=5), cut)
    rep = train_surrogate(library, SurrogateConfig(**base, steps=4), cut)
    assert rep["resumed_after_epoch"] == 1 and not Path(f"{cut}.partial").exists()
    a, b = load_model(ref)["state"], load_model(cut)["state"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_training_of_one_step_says_one_step_and_one_epoch(library: FieldLibrary) -> None:
    said: list[str] = []
    rep = train_surrogate(library, SurrogateConfig(width=4, depth=1, steps=1), say=said.append)
    assert said == ["training on 12 samples: 1 step, 1 epoch of 2"] and rep["steps"] == 1


def test_a_model_file_of_before_steps_norm_and_canonical_reads_as_the_plain_network(
    library: FieldLibrary, tmp_path: Path
) -> None:
    """A model written before ``steps``, ``norm`` and ``canonical`` were settings has none of
    them in its info: it is the plain network, not one of today's defaults (canonical, group
    normalisation), and predicts and evaluates as it did."""
    import torch

    from gatetrace.wind.surrogate import evaluate_surrogate

    new = tmp_path / "new.pt"
    cfg = SurrogateConfig(width=4, depth=1, epochs=1, canonical=False, norm=False)
    train_surrogate(library, cfg, new)
    blob = torch.load(new, weights_only=True)
    info = json.loads(blob["info"])
    for conf in (info["config"], info["report"]["config"]):
        for key in ("steps", "norm", "canonical"):
            del conf[key]
    del info["report"]["steps"]
    old = tmp_path / "old.pt"
    torch.save({**blob, "info": json.dumps(info)}, old)
    angles = np.array([10.0, 100.0, 200.0])
    np.testing.assert_array_equal(predict_fields(old, angles)[0], predict_fields(new, angles)[0])
    a, b = evaluate_surrogate(old, library), evaluate_surrogate(new, library)
    assert a["mean_surrogate_rel_rmse"] == b["mean_surrogate_rel_rmse"]


def test_a_library_too_small_to_train_on_says_what_to_change(
    library: FieldLibrary, tmp_path: Path
) -> None:
    """A library of too few directions was "a library of 1 directions is too small to hold
    some out", also with none held out, and with no word of what to change."""

    def part(n: int) -> FieldLibrary:
        step = library.num_directions // n
        return FieldLibrary(library.mean[::step], library.rms[::step], library.solid,
                            library.angles_deg[::step], library.meta)  # fmt: skip

    path = tmp_path / "sur.pt"
    with pytest.raises(GatetraceError, match=r"holds 1 direction: use a library of more direc"):
        train_surrogate(part(1), SurrogateConfig(width=4, epochs=1, holdout_every=0), path)
    two = r"2 directions, 1 of them held out \(--holdout-every 4\): use a library of more"
    with pytest.raises(GatetraceError, match=two + " directions; give --holdout-every 0"):
        train_surrogate(part(2), SurrogateConfig(width=4, epochs=1), path)
    with pytest.raises(GatetraceError, match="--holdout-every 4 from offset 3 holds none of the "):
        train_surrogate(part(2), SurrogateConfig(width=4, epochs=1, holdout_offset=3), path)
    assert not list(tmp_path.iterdir())


def test_evaluating_on_too_few_training_directions_says_which_is_missing(
    library: FieldLibrary, tmp_path: Path
) -> None:
    """A library of the model's city holding one of its training directions was refused as
    holding "no direction the surrogate was not trained on", though all but one were."""
    from gatetrace.wind.surrogate import evaluate_surrogate

    even = FieldLibrary(library.mean[::2], library.rms[::2], library.solid,
                        library.angles_deg[::2], library.meta)  # fmt: skip
    path = tmp_path / "sur.pt"
    train_surrogate(even, SurrogateConfig(width=4, epochs=1, holdout_every=0), path)
    with pytest.raises(GatetraceError, match=r"no direction the surrogate .* was not trained on "
                       r"\(it was trained on 0°, 90°, 180°, 270°\)"):  # fmt: skip
        evaluate_surrogate(path, even)
    three = FieldLibrary(library.mean[:3], library.rms[:3], library.solid,
                         np.array([0.0, 120.0, 240.0]), library.meta)  # fmt: skip
    with pytest.raises(GatetraceError, match="holds 1 direction of those the surrogate"):
        evaluate_surrogate(path, three)
