"""The scripts and benchmarks that reproduce figures the docs quote: a fast run of each on tiny
inputs (its table's columns, its figures on a case known by hand) and its refusal of bad
arguments. Correctness only, never timing."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gatetrace.groups import GroupSpec, ObservationGroup
from gatetrace.trace.schema import write_traces
from gatetrace.trace.synthetic import flown_by, synthetic_traces

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "scripts"))  # (a script imports its neighbour)


@pytest.fixture(autouse=True)
def _threads_kept():
    """The thread counts of torch and numba as they were before each test: the benchmarks set
    them (``set_compute_threads``) in this process, and the next test files should not see it."""
    import numba
    import torch

    before = torch.get_num_threads(), numba.get_num_threads()
    yield
    if numba.get_num_threads() != before[1]:
        numba.set_num_threads(before[1])
    if torch.get_num_threads() != before[0]:
        torch.set_num_threads(before[0])


def load(path: str) -> ModuleType:
    """The script at ``path`` (from the repository's root) as a module, its ``main`` not run."""
    spec = importlib.util.spec_from_file_location(Path(path).stem, ROOT / path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def table(out: str) -> list[list[str]]:
    """The cells of every Markdown table row printed (header and separator left out)."""
    rows = [line for line in out.splitlines() if line.startswith("|") and "---" not in line]
    return [[c.strip() for c in line.strip("|").split("|")] for line in rows]


def refused(mod: ModuleType, argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """``mod.main(argv)`` exits 2 with one argparse error; its stderr."""
    with pytest.raises(SystemExit) as exc:
        mod.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "error:" in err and "Traceback" not in err
    return err


# --- scripts/explain_baseline_distance.py -------------------------------------------------------


@pytest.fixture(scope="module")
def distance() -> ModuleType:
    return load("scripts/explain_baseline_distance.py")


def test_baseline_distance_on_a_case_known_by_hand(distance, tmp_path, capsys) -> None:
    two = GroupSpec((ObservationGroup("a", 0, 1), ObservationGroup("b", 1, 3)))
    tr = synthetic_traces(2, 4, groups=two, lags={})
    # a: 0, 1, 0, 1, … (mean 0.5: 0.5 from the data, spacing 1); b: constant (mean on the data)
    tr.obs[:, 0] = np.arange(8) % 2
    tr.obs[:, 1:] = 2.0
    path = write_traces(tmp_path / "t.parquet", tr)
    distance.main([str(path)])
    rows = table(capsys.readouterr().out)
    assert rows[0] == list(distance.COLUMNS)
    a, b = rows[1], rows[2]
    assert a[:5] == ["a", "1", "0.5", "1", "0.5"]
    # masked by the mean, a row is 0.5 from the nearest observation (itself with a at 0 or 1),
    # where two distinct observations are 1 apart; by zero, a row is another row (a at 0)
    assert a[5:7] == ["0.5", "0.5"] and a[7:] == ["0", "0"]
    assert b[:5] == ["b", "2", "0", "0", "—"]
    assert b[5] == "0" and b[7:] == ["2.83", "2.83"]  # (zero: b (2, 2) → (0, 0), √8 away)


def test_baseline_distance_refuses_bad_arguments(distance, tmp_path, capsys) -> None:
    assert "does not exist" in refused(distance, [str(tmp_path / "none.parquet")], capsys)
    path = write_traces(tmp_path / "t.parquet", synthetic_traces(1, 5))
    assert "--rows" in refused(distance, [str(path), "--rows", "0"], capsys)
    tr = synthetic_traces(1, 5)
    tr.obs[3, 4] = np.nan
    nan = write_traces(tmp_path / "nan.parquet", tr)
    err = refused(distance, [str(path), str(nan)], capsys)
    assert "column obs_04 holds a NaN or infinite value at row 3" in err


def test_baseline_distance_draws_its_rows_by_the_seed(distance, tmp_path, capsys) -> None:
    path = write_traces(tmp_path / "t.parquet", synthetic_traces(2, 30))
    outs = []
    for seed in (0, 0, 1):
        distance.main([str(path), "--rows", "7", "--seed", str(seed)])
        outs.append(capsys.readouterr().out)
    assert outs[0] == outs[1] and outs[0] != outs[2]
    assert "60 rows, 2 trajectories, 7 measured" in outs[0]


# --- benchmarks/explain_stages.py ---------------------------------------------------------------


@pytest.fixture(scope="module")
def stages() -> ModuleType:
    return load("benchmarks/explain_stages.py")


SMALL = dict(embed_large=8, embed_small=4, gate_hidden=8, fusion_width=16, fusion_layers=1,
             raw_width=16, trunk_width=16, trunk_depth=1, lstm_hidden=16)  # fmt: skip


def small_policy(seed: int = 0):
    import torch

    from gatetrace.policy import GroupGatedPolicy
    from gatetrace.policy.config import PolicyConfig

    torch.manual_seed(seed)
    return GroupGatedPolicy(PolicyConfig(**SMALL)).eval()


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A run folder of a small random policy and short synthetic trajectories it flew,
    recorded on one thread."""
    import torch

    from gatetrace._io import sha256_file
    from gatetrace.train.checkpoint import save_model

    root = tmp_path_factory.mktemp("stages")
    (root / "run").mkdir()
    policy = small_policy()
    save_model(root / "run" / "model.safetensors", policy)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        tr = flown_by(policy, synthetic_traces(2, [7, 5]))
    finally:
        torch.set_num_threads(threads)
    tr.meta.model_sha256 = sha256_file(root / "run" / "model.safetensors")
    return root / "run", write_traces(root / "t.parquet", tr)


@settings(max_examples=6, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 10), min_size=1, max_size=4),
    seed=st.integers(0, 2**16),
)
def test_flown_by_gives_a_trace_its_policy_replays_exactly(lengths, seed) -> None:
    import torch

    from gatetrace.explain.replay import replay

    policy = small_policy(seed % 3)
    tr = flown_by(policy, synthetic_traces(len(lengths), lengths, seed=seed))
    assert tr.meta.extra["torch_threads"] == torch.get_num_threads()
    assert tr.meta.variant == policy.config.variant
    rep = replay(policy, tr)  # (the same thread count: the same rounding, bit for bit)
    assert rep.max_prob_error == 0.0 and rep.attempts == ((torch.get_num_threads(), 0.0),)
    np.testing.assert_array_equal(tr.action, tr.action_probs.argmax(-1))
    np.testing.assert_allclose(tr.shares.sum(axis=1), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(tr.shares, rep.shares.numpy())


def test_explain_stages_times_each_stage_against_its_baseline(stages, tiny_run, capsys) -> None:
    run, trace = tiny_run
    stages.main([str(run), str(trace), "--rounds", "2", "--ig-steps", "4"])
    out = capsys.readouterr().out
    rows = table(out)
    assert rows[0] == list(stages.COLUMNS)
    labels = [r[0] for r in rows[1:]]
    # (recorded on 1 thread, replayed on 1: no baseline replay on another count)
    assert labels == ["replay", "step ablation", "sequence ablation", "IG 4", "IG 4, doubled"]
    assert "2 round(s)" in out
    by = {r[0]: r for r in rows[1:]}
    assert by["replay"][5].endswith("max prob error 0")  # (the rollout's own thread count)
    assert by["IG 4"][4] == "—" and float(by["IG 4, doubled"][4]) > 0
    for r in rows[1:]:
        assert r[1] == "1" and float(r[3]) <= float(r[2])  # the least is at most the median


def test_explain_stages_replays_on_the_recorded_count_as_its_baseline(stages, capsys) -> None:
    argv = ["--preset", "cpu", "--trajectories", "2", "--steps", "4",
            "--rounds", "1", "--stages", "replay", "--record-threads", "2"]  # fmt: skip
    stages.main(argv)
    out = capsys.readouterr().out
    rows = table(out)[1:]
    assert [(r[0], r[1]) for r in rows] == [("replay", "1"), ("replay (recorded)", "2")]
    assert float(rows[1][4]) > 0 and rows[0][4] == "—"
    assert "the cpu preset's network (randomly initialised, seed 0)" in out


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        ([], "give RUN and TRACES, or --preset"),
        (["RUN"], "give RUN and TRACES, or --preset"),
        (["RUN", "T", "--preset", "cpu"], "give RUN and TRACES, or --preset"),
        (["--preset", "cpu", "--ig-steps", "1"], "--ig-steps: must be at least 2"),
        (["--preset", "cpu", "--stages", "replay,bogus"], "argument --stages"),
        (["--preset", "cpu", "--rounds", "0"], "argument --rounds"),
        (["--preset", "bogus"], "policy preset must be one of"),
        (["--preset", "cpu", "--steps", "0"], "argument --steps"),
    ],
)
def test_explain_stages_refuses_bad_arguments(stages, argv, says, capsys) -> None:
    assert says in refused(stages, argv, capsys)


def test_explain_stages_refuses_a_trace_another_model_recorded(
    stages, tiny_run, tmp_path, capsys
) -> None:
    from gatetrace.policy import GroupGatedPolicy
    from gatetrace.policy.config import PolicyConfig
    from gatetrace.train.checkpoint import save_model

    _, trace = tiny_run
    save_model(tmp_path / "other.safetensors", GroupGatedPolicy(PolicyConfig(lstm_hidden=8)))
    err = refused(stages, [str(tmp_path / "other.safetensors"), str(trace)], capsys)
    assert "was recorded by another model" in err


def test_explain_stages_refuses_a_trace_of_non_finite_observations(
    stages, tiny_run, tmp_path, capsys
) -> None:
    from gatetrace.trace.schema import read_traces

    run, trace = tiny_run
    tr = read_traces(trace)
    tr.obs[2, 7] = np.inf
    bad = write_traces(tmp_path / "inf.parquet", tr)
    err = refused(stages, [str(run), str(bad)], capsys)
    assert "column obs_07 holds a NaN or infinite value at row 2" in err


# --- scripts/surrogate_baselines.py ------------------------------------------------------------


@pytest.fixture(scope="module")
def baselines() -> ModuleType:
    return load("scripts/surrogate_baselines.py")


def inflow_library(directions: int = 8, n: int = 8, nz: int = 4, dx: float = 10.0):
    """A library whose mean wind is the inflow profile turned to the direction at every node
    above the ground, with one building column; ``(library, profile)``."""
    from dataclasses import asdict

    from gatetrace.wind.library import FORMAT_VERSION, FieldLibrary
    from gatetrace.wind.solver import SolverConfig, inflow_profile

    solver = SolverConfig()
    angles = np.arange(directions) * 360.0 / directions
    solid = np.zeros((n, n, nz), dtype=np.uint8)
    solid[..., 0] = 1
    solid[3, 4, :3] = 1
    z = (np.arange(nz) - 0.5) * dx
    prof = inflow_profile(z, solver).astype(np.float32)
    mean = np.zeros((directions, 3, n, n, nz), dtype=np.float32)
    for d, a in enumerate(np.radians(angles)):
        mean[d, 0] = prof * np.cos(a)
        mean[d, 1] = prof * np.sin(a)
    mean[:, :, solid.astype(bool)] = 0.0
    meta = {"dx": dx, "city_size_m": n * dx, "solver": asdict(solver),
            "format_version": FORMAT_VERSION}  # fmt: skip
    rms = np.zeros((directions, n, n, nz), dtype=np.float32)
    return FieldLibrary(mean, rms, solid, angles, meta), prof[1:]


def test_surrogate_baselines_of_a_field_that_is_the_inflow(baselines) -> None:
    lib, prof = inflow_library()
    rows, profile = baselines.measure(lib, 4, 1)
    assert [r[0] for r in rows] == ["training (6)", "held out (2)"]
    assert [r[1] for r in rows] == ["48", "2"]  # (the training directions' 8 images each)
    # every fluid node of level k holds |u|² = p_k² over its 3 components; the building column
    # takes as many nodes from each of the first two levels
    fluid = np.array([63, 63, 64])
    want = float(np.sum(fluid * prof**2) / (3 * fluid.sum()))
    for r in rows:
        assert r[2] == f"{want:.3f}" and r[3] == "0.000" and r[4] == "0.000"
    assert [p[0] for p in profile] == ["5", "15", "25"]
    assert [p[1] for p in profile] == [p[2] for p in profile] == [f"{v:.3f}" for v in prof]


def test_surrogate_baselines_prints_its_tables_and_refuses_bad_arguments(
    baselines, tmp_path, capsys
) -> None:
    lib, _ = inflow_library()
    lib.save(tmp_path / "lib.npz")
    baselines.main(["--library", str(tmp_path / "lib.npz")])
    rows = table(capsys.readouterr().out)
    assert rows[0] == list(baselines.COLUMNS) and rows[3] == list(baselines.PROFILE_COLUMNS)
    assert "does not exist" in refused(baselines, ["--library", str(tmp_path / "no.npz")], capsys)
    err = refused(baselines, ["--library", str(tmp_path / "lib.npz"), "--holdout-every", "1"],
                  capsys)  # fmt: skip
    assert "holdout_every must be 0 (none) or ≥ 2" in err
    from gatetrace.errors import GatetraceError

    with pytest.raises(GatetraceError, match="a library of 2 directions is too small"):
        baselines.measure(inflow_library(directions=2)[0], 2, 1)


# --- benchmarks/surrogate_precision.py ----------------------------------------------------------


@pytest.fixture(scope="module")
def precision() -> ModuleType:
    return load("benchmarks/surrogate_precision.py")


def test_surrogate_precision_times_both_against_float32(precision, tmp_path, capsys) -> None:
    lib, _ = inflow_library()
    lib.save(tmp_path / "lib.npz")
    argv = ["--library", str(tmp_path / "lib.npz"), "--width", "4", "--depth", "1",
            "--epochs", "2", "--rounds", "1"]  # fmt: skip
    precision.main(argv)
    out = capsys.readouterr().out
    rows = table(out)
    assert rows[0] == list(precision.COLUMNS)
    assert [r[0] for r in rows[1:]] == ["float32", "bfloat16"]
    assert rows[1][3] == "1.00" and float(rows[2][3]) > 0
    assert "width 4, depth 1, batch 8, 1 thread(s), 2 epoch(s) each, 1 round(s)" in out
    assert "CPU flags: " in out


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--epochs", "0"], "argument --epochs"),
        (["--threads", "0"], "argument --threads"),
        (["--width", "2"], "surrogate width must be ≥ 4"),
        (["--depth", "6"], "surrogate depth must be 1 to 5"),
        (["--library", "missing.npz"], "does not exist"),
    ],
)
def test_surrogate_precision_refuses_bad_arguments(precision, argv, says, capsys) -> None:
    assert says in refused(precision, argv, capsys)


# --- benchmarks/hypervolume_speed.py ------------------------------------------------------------


@pytest.fixture(scope="module")
def hv() -> ModuleType:
    pytest.importorskip("moocore")
    return load("benchmarks/hypervolume_speed.py")


def test_hypervolume_speed_agrees_with_moocore(hv, capsys) -> None:
    hv.main(["--sizes", "5x2,4x3", "--repeat", "1", "--seed", "3"])
    rows = table(capsys.readouterr().out)
    assert rows[0] == list(hv.COLUMNS)
    assert [r[:2] for r in rows[1:]] == [["5", "2"], ["4", "3"]]
    for r in rows[1:]:
        assert float(r[5]) < 1e-12 and float(r[2]) > 0 and float(r[4]) > 0


@settings(max_examples=20, deadline=None)
@given(n=st.integers(1, 30), d=st.integers(2, 4), seed=st.integers(0, 2**16))
def test_hypervolume_speed_draws_a_front_of_non_dominated_points(hv, n, d, seed) -> None:
    from gatetrace.trace.preferences import pareto_front

    p = hv.front(np.random.default_rng(seed), n, d)
    assert p.shape == (n, d) and np.all(p > 0)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 1.0)
    assert pareto_front(p).all()


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--sizes", "5x1"], "at least 2 objectives"),
        (["--sizes", "5"], "a size is POINTSxOBJECTIVES"),
        (["--sizes", "0x2"], "argument --sizes"),
        (["--repeat", "0"], "argument --repeat"),
    ],
)
def test_hypervolume_speed_refuses_bad_arguments(hv, argv, says, capsys) -> None:
    assert says in refused(hv, argv, capsys)


# --- benchmarks/trace_io.py ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def trace_io() -> ModuleType:
    return load("benchmarks/trace_io.py")


def test_trace_io_times_each_width_beside_the_baseline(trace_io, capsys) -> None:
    trace_io.main(["--widths", "40", "--trajectories", "1", "--steps", "3", "--repeat", "1"])
    rows = table(capsys.readouterr().out)
    assert rows[0] == list(trace_io.COLUMNS)
    assert [r[0] for r in rows[1:]] == ["16 (urban drone, baseline)", "40"]
    for r in rows[1:]:
        w, rd, ratio = (float(x) for x in r[1:])
        assert w > 0 and rd > 0 and ratio == pytest.approx(rd / w, rel=0.05, abs=0.01)


@pytest.mark.parametrize(
    ("argv", "says"),
    [(["--widths", "3"], "a width is at least 4"), (["--repeat", "0"], "argument --repeat")],
)
def test_trace_io_refuses_bad_arguments(trace_io, argv, says, capsys) -> None:
    assert says in refused(trace_io, argv, capsys)


# --- benchmarks/lstm_inference_step.py ----------------------------------------------------------


@pytest.fixture(scope="module")
def lstm_step() -> ModuleType:
    return load("benchmarks/lstm_inference_step.py")


def test_lstm_inference_step_times_the_cell_against_nn_lstm(lstm_step, capsys) -> None:
    lstm_step.main(["--presets", "cpu", "--batch", "3", "--seconds", "0.01", "--rounds", "1"])
    out = capsys.readouterr().out
    rows = table(out)
    assert rows[0] == list(lstm_step.COLUMNS)
    assert rows[1][:3] == ["cpu", "3", "64"] and float(rows[1][5]) > 0
    assert "1 thread(s), median of 1" in out


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--presets", "cpu,bogus"], "argument --presets"),
        (["--seconds", "0"], "argument --seconds"),
        (["--batch", "0"], "argument --batch"),
    ],
)
def test_lstm_inference_step_refuses_bad_arguments(lstm_step, argv, says, capsys) -> None:
    assert says in refused(lstm_step, argv, capsys)


# --- scripts/first_use_compile.py --------------------------------------------------------------


@pytest.fixture(scope="module")
def first_use() -> ModuleType:
    return load("scripts/first_use_compile.py")


def test_first_use_compile_tables_the_medians_of_both_caches(first_use) -> None:
    # (a real run compiles every kernel in a new process: about a minute; the parts here)
    def run(*t: float) -> dict[str, float]:
        return dict(zip(first_use.STAGES, t, strict=True))

    empty = [run(1.0, 14.0, 11.0), run(3.0, 16.0, 13.0), run(2.0, 15.0, 12.5)]
    filled = [run(1.0, 0.1, 0.2), run(1.5, 0.05, 0.1), run(1.2, 0.06, 0.3)]
    assert first_use.rows(empty, filled) == [
        [first_use.STAGES[0], "2.00", "1.20", "0.80"],
        [first_use.STAGES[1], "15.00", "0.06", "14.94"],
        [first_use.STAGES[2], "12.50", "0.20", "12.30"],
    ]


def test_first_use_compile_names_a_failed_measuring_process(first_use, tmp_path) -> None:
    with pytest.raises(RuntimeError, match=r"failed \(exit 2\): .*--drones: must be at least 1"):
        first_use.run_child(str(tmp_path), 0)


@pytest.mark.parametrize("argv", [["--runs", "0"], ["--drones", "0"], ["--runs", "x"]])
def test_first_use_compile_refuses_bad_arguments(first_use, argv, capsys) -> None:
    assert f"argument {argv[0]}" in refused(first_use, argv, capsys)


# --- scripts/ig_nodes_check.py ------------------------------------------------------------------


@pytest.fixture(scope="module")
def ig_nodes() -> ModuleType:
    return load("scripts/ig_nodes_check.py")


def test_ig_nodes_check_tables_each_rule(ig_nodes, tiny_run, capsys) -> None:
    run, trace = tiny_run
    argv = [str(run), str(trace), "--rows", "5", "--nodes", "4,8", "--start", "4",
            "--doublings", "1,2"]  # fmt: skip
    ig_nodes.main(argv)
    out = capsys.readouterr().out
    rows = table(out)
    assert rows[0] == list(ig_nodes.COLUMNS)
    assert [r[:2] for r in rows[1:]] == [
        ["4 nodes", "4"], ["8 nodes", "8"], ["4, doubled up to 1×", "8"],
        ["4, doubled up to 2×", "16"],
    ]  # fmt: skip
    assert rows[1][3] == "4" and rows[2][3] == "8"
    # a doubled step costs all its passes: from 4 (none doubled) to 4 + 8 (+ 16)
    assert 4 <= float(rows[3][3]) <= 12 and 4 <= float(rows[4][3]) <= 28
    done = [float(r[2].rstrip("%")) for r in rows[1:]]
    assert done[2] >= done[0] and done[3] >= done[2]  # (a doubling keeps the complete steps)
    assert "5 of 12 steps (seed 0)" in out


def test_ig_nodes_check_subset_keeps_the_rows_it_names(ig_nodes, tiny_run) -> None:
    from gatetrace.explain.replay import replay
    from gatetrace.explain.run import load_run
    from gatetrace.trace.schema import read_traces

    run, trace = tiny_run
    policy, _ = load_run(run)
    rep = replay(policy, read_traces(trace))
    part = ig_nodes.subset(rep, np.array([1, 4, 9]))
    assert part.n_rows == 3
    np.testing.assert_array_equal(part.state_h.numpy(), rep.state_h.numpy()[[1, 4, 9]])
    np.testing.assert_array_equal(part.actions.numpy(), rep.actions.numpy()[[1, 4, 9]])


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--rows", "0"], "argument --rows"),
        (["--nodes", "32,1"], "argument --nodes"),
        (["--start", "1"], "argument --start"),
        (["--doublings", "0"], "argument --doublings"),
        (["--nodes", "x"], "argument --nodes"),
    ],
)
def test_ig_nodes_check_refuses_bad_arguments(ig_nodes, tiny_run, argv, says, capsys) -> None:
    run, trace = tiny_run
    assert says in refused(ig_nodes, [str(run), str(trace), *argv], capsys)


def test_ig_nodes_check_refuses_too_many_nodes(ig_nodes, tiny_run, capsys) -> None:
    run, trace = tiny_run
    err = refused(ig_nodes, [str(run), str(trace), "--nodes", "8192"], capsys)
    assert "IG steps must be a whole number in [2, 4096]" in err


# --- scripts/collision_miss_check.py ------------------------------------------------------------


@pytest.fixture(scope="module")
def collision() -> ModuleType:
    return load("scripts/collision_miss_check.py")


def test_collision_miss_check_finds_a_cut_corner_and_a_way_out(collision) -> None:
    height = np.zeros((4, 4))
    height[1, 1] = 30.0  # one building cell: x, y in [10, 20) m, 30 m tall
    p0 = np.array([[5.0, 15.4, 10.0], [5.0, 5.0, 10.0], [5.0, 5.0, 10.0], [21.0, 5.0, 10.0]])
    # across the cell's corner at (10, 10), 0.2 m deep at most; beside it; out of the top; past it
    p1 = np.array([[15.4, 5.0, 10.0], [35.0, 5.0, 10.0], [5.0, 5.0, 45.0], [21.0, 35.0, 10.0]])
    building, out = collision.misses(height, 10.0, 40.0, 40.0, p0, p1, 200)
    assert building.tolist() == [True, False, False, False]
    assert out.tolist() == [False, False, True, False]


def test_collision_miss_check_counts_on_the_small_env(collision, capsys) -> None:
    argv = ["--env-preset", "small", "--drones", "6", "--steps", "8", "--samples", "50"]
    collision.main(argv)
    out = capsys.readouterr().out
    rows = table(out)
    assert rows[0] == list(collision.COLUMNS)
    checked, through, away, hits, seen = (int(v) for v in rows[1][:5])
    assert through == away == 0 and seen == hits  # (the env misses none; the control sees all)
    assert 0 < checked + hits <= 6 * 8
    assert "6 drones × 8 steps, small env, seed 0" in out


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--drones", "0"], "argument --drones"),
        (["--samples", "1"], "argument --samples"),
        (["--random-share", "1.5"], "argument --random-share"),
        (["--env-preset", "bogus"], "env preset must be one of"),
    ],
)
def test_collision_miss_check_refuses_bad_arguments(collision, argv, says, capsys) -> None:
    assert says in refused(collision, argv, capsys)


def test_the_scripts_print_their_help(distance, stages, baselines, precision, hv, capsys) -> None:
    for mod in (distance, stages, baselines, precision, hv):
        with pytest.raises(SystemExit) as exc:
            mod.main(["--help"])
        assert exc.value.code == 0
        assert capsys.readouterr().out.startswith("usage:")


def test_a_benchmark_runs_from_the_command_line() -> None:
    # (a benchmark imports its neighbour _args.py: run as ``python benchmarks/X.py``, its folder
    # is the first on the path; one subprocess for all, each costs the imports of torch)
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    r = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "explain_stages.py"), "--rounds", "0"],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "explain_stages.py: error: argument --rounds" in r.stderr


# --- scripts/solver_spinup_check.py -------------------------------------------------------------


@pytest.fixture(scope="module")
def spinup() -> ModuleType:
    return load("scripts/solver_spinup_check.py")


def test_spinup_check_reproduces_the_librarys_own_start_and_measures_a_later_one(spinup) -> None:
    from test_wind_field import CFG, box_city, small_library

    lib = small_library()
    start = CFG.spinup_flowthroughs
    rows = spinup.measure(lib, box_city(), [90.0], [start, start + 0.25])
    assert [r[0] for r in rows] == ["90", "90", "90"]
    assert rows[0][1].endswith("(library)") and rows[0][4] == "0"
    # the library's own start: the solver is deterministic, so its field again, to the bit
    assert rows[1][1].startswith(f"{start:g}–") and rows[1][4] == rows[1][5] == "0.000"
    assert rows[1][2] == str(lib.meta["directions"][2]["windows"])
    # a later start averages another stretch of the flow: another field, by as much from the
    # library as from the run before (which is the library's field)
    assert rows[2][1].startswith(f"{start + 0.25:g}–")
    assert float(rows[2][4]) > 0 and rows[2][4] == rows[2][5]


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--threads", "0"], "--threads must be at least 1"),
        (["--city", "small"], "is not of city 'small'"),
        (["--direction", "7"], "direction 7° is not in the library"),
        (["--city", "nowhere"], "built-in city must be"),
    ],
)
def test_spinup_check_refuses_bad_arguments(spinup, argv, says, capsys, monkeypatch) -> None:
    from test_wind_field import small_library

    lib = small_library()
    monkeypatch.setattr(spinup.FieldLibrary, "load", classmethod(lambda cls, path: lib))
    if argv[0] == "--direction":  # (the box city's library, so that only the direction is wrong)
        from test_wind_field import box_city

        monkeypatch.setattr(spinup, "builtin_city", lambda name, seed: box_city())
    assert says in refused(spinup, argv, capsys)


# --- scripts/library_summary.py -----------------------------------------------------------------


@pytest.fixture(scope="module")
def summary_script() -> ModuleType:
    return load("scripts/library_summary.py")


def test_library_summary_of_a_library_whose_wind_is_the_inflow(summary_script, capsys) -> None:
    from dataclasses import replace

    lib, _ = inflow_library(directions=8, n=8, nz=8)
    lib.meta["directions"] = [
        {"angle_deg": float(a), "steps": 100 + d, "windows": 4 + d % 2, "converged": d != 3,
         "residual": 0.02 + d / 1000, "wall_s": 1.5, "mlups": 10.0}
        for d, a in enumerate(lib.angles_deg)
    ]  # fmt: skip
    lib.meta["ceiling_m"] = 60.0
    rows = dict(summary_script.summary(lib))
    assert rows["steps per direction"] == "100–107" and rows["averaging windows"] == "4–5"
    assert (
        rows["converged"] == "7 of 8" and rows["not converged (standard error)"] == "135° (0.023)"
    )
    assert rows["solver time (s)"] == "12.0"
    # the wind is the inflow profile turned: every direction's speed is the profile's, the
    # blend of its two neighbours, 45° on either side, the field times cos 45° (an error of
    # 1 − cos 45°)
    want = f"{1 - np.cos(np.radians(45.0)):.3f}"
    assert rows["blending, all directions: mean (range)"] == f"{want} ({want}–{want})"
    # another library of the same lattice: the relative difference per direction
    other = replace(lib, mean=lib.mean * 1.1)
    assert np.allclose(summary_script.differences(lib, other), 0.1, atol=1e-6)
    with pytest.raises(Exception, match="not of one city"):
        summary_script.differences(lib, replace(lib, solid=1 - lib.solid))


def test_library_summary_refuses_a_missing_file(summary_script, tmp_path, capsys) -> None:
    assert "does not exist" in refused(
        summary_script, ["--library", str(tmp_path / "no.npz")], capsys
    )


# --- scripts/make_example_site.py ---------------------------------------------------------------


def test_make_example_site_rewrites_the_shipped_file_and_names_it(
    tmp_path, monkeypatch, capsys
) -> None:
    # "Deterministic: rewrites the same file"; its line named site.geojson, where it writes
    # examples/site.geojson
    site = load("scripts/make_example_site.py")
    monkeypatch.setattr(site, "OUT", tmp_path / "examples" / "site.geojson")
    monkeypatch.setattr(sys, "argv", ["make_example_site.py"])
    site.main()
    assert capsys.readouterr().out == "wrote examples/site.geojson: 70 buildings\n"
    shipped = (ROOT / "examples" / "site.geojson").read_bytes()
    assert (tmp_path / "examples" / "site.geojson").read_bytes() == shipped


# --- scripts/rollout_memory.py ------------------------------------------------------------------


def test_rollout_memory_measures_under_the_estimate_the_refusal_uses(capsys) -> None:
    """The records of a rollout take fewer bytes per drone-step than ``gatetrace rollout``'s
    refusal counts (its estimate is an upper bound, so it refuses no rollout that it has
    measured to fit), and the table gives that estimate."""
    from gatetrace.groups import URBAN_DRONE_GROUPS
    from gatetrace.trace.rollout import record_bytes_per_step

    mod = load("scripts/rollout_memory.py")
    assert mod.main(["--drones", "64"]) == 0
    rows = table(capsys.readouterr().out)
    assert rows[0][0] == "drones" and rows[1][0] == "64"
    measured, estimate = int(rows[1][3]), int(rows[1][4])
    assert estimate == record_bytes_per_step(URBAN_DRONE_GROUPS, faults=False)
    assert 0 < measured < estimate
    assert "--drones takes positive whole numbers" in refused(mod, ["--drones", "0"], capsys)


# --- benchmarks/city_import.py -------------------------------------------------------------------


@pytest.fixture(scope="module")
def city_import() -> ModuleType:
    return load("benchmarks/city_import.py")


def test_city_import_times_the_import_beside_its_baselines(city_import, capsys) -> None:
    from gatetrace.city.geojson import city_from_geojson

    city_import.main(["--sizes", "4", "--repeat", "1"])
    out = capsys.readouterr().out
    assert "CPUs, load average" in out.splitlines()[0]  # (the machine the figures are of)
    rows = table(out)
    assert rows[0] == list(city_import.COLUMNS)
    assert [r[:2] for r in rows[1:]] == [["4", "lonlat"], ["4", "metres"]]
    for r in rows[1:]:
        parse, whole, ratio, raster, to_raster = (float(r[i]) for i in (3, 4, 5, 6, 7))
        assert parse > 0 and whole > 0 and raster > 0
        assert ratio == pytest.approx(whole / parse, rel=0.02)
        assert to_raster == pytest.approx(whole / raster, rel=0.02)
        city = city_from_geojson(city_import.site(4, r[1], 0), name=f"site-4-{r[1]}")
        assert r[-1] == city.digest()[:12]  # (the file's name is the city's)


def test_city_import_sites_are_seeded_and_lose_no_building(city_import) -> None:
    from gatetrace.city.geojson import city_from_geojson

    for coordinates in city_import.COORDINATES:
        site = city_import.site(30, coordinates, 5)
        assert site == city_import.site(30, coordinates, 5) != city_import.site(30, coordinates, 6)
        assert len(city_from_geojson(site).buildings) == 30


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--sizes", "0"], "argument --sizes"),
        (["--coordinates", "feet"], "unknown 'feet'"),
        (["--resolution", "0.1"], "must be in [0.25, 50] m"),
        (["--repeat", "0"], "argument --repeat"),
    ],
)
def test_city_import_refuses_bad_arguments(city_import, argv, says, capsys) -> None:
    assert says in refused(city_import, argv, capsys)


def test_trace_digest_cost_prints_its_line(tmp_path, capsys) -> None:
    from gatetrace.trace import write_traces
    from gatetrace.trace.synthetic import synthetic_traces

    path = write_traces(tmp_path / "t.parquet", synthetic_traces(2, [40, 30], seed=0))
    load("scripts/trace_digest_cost.py").main([str(path), "--repeat", "1"])
    line = capsys.readouterr().out.strip()
    assert re.fullmatch(
        r"70 rows \(\d+\.\d\d MB\): write \d+\.\d ms, read \d+\.\d ms, digest \d+\.\d ms "
        r"\(least of 1\)",
        line,
    ), line
