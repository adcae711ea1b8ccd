"""The analyze and report commands: files written, one-line errors with exit status 2."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gatetrace.cli import main
from gatetrace.groups import GroupSpec
from gatetrace.trace import write_traces
from gatetrace.trace.synthetic import synthetic_traces


def test_analyze_writes_json_and_csv(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = write_traces(tmp_path / "unconstrained.parquet", synthetic_traces(2, 120, seed=1))
    b = write_traces(tmp_path / "constrained.parquet", synthetic_traces(2, 100, seed=2))
    out = tmp_path / "analysis"
    assert (
        main(
            [
                "analyze",
                str(a),
                str(b),
                "--out",
                str(out),
                "--delta",
                "wind,distance",
                "--window",
                "20",
                "--fdr",
                "by",
                "--trend-degree",
                "2",
            ]
        )
        == 0
    )
    for name in ("unconstrained", "constrained"):
        data = json.loads((out / name / "analysis.json").read_text())
        assert data["meta"]["config"]["window"] == 20 and data["meta"]["config"]["fdr"] == "by"
        assert data["meta"]["config"]["trend_degree"] == 2
        assert set(data["delta_change"]) == {"wind", "distance"}
        assert (out / name / "table3.csv").read_text().startswith("mode,category,dtw_mean")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["analyze", "missing.parquet"], "does not exist"),
        (["analyze", "{good}", "--cost", "cosine"], "local cost"),
        (["analyze", "{good}", "--fdr", "holm"], "false-discovery-rate method must be 'bh'"),
        (["analyze", "{good}", "--trend-degree", "7"], "trend degree must be a whole number in"),
        (["analyze", "{good}", "--delta", "lidar"], "not observation groups"),
        # (an empty value skipped the delta analysis without a word)
        (["analyze", "{good}", "--delta", ""], "--delta names no category (got '')"),
        (["analyze", "{good}", "--delta", " , "], "--delta names no category (got ' , ')"),
        (
            ["analyze", "{good}", "--delta", "wind, wind"],
            "categories name 'wind' twice (wind, wind)",
        ),
        (["report", "{tmp}"], "holds no traces"),
    ],
)
def test_errors_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    good = write_traces(tmp_path / "t.parquet", synthetic_traces(1, 60))
    argv = [a.format(good=good, tmp=tmp_path) for a in args]
    assert main([*argv, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and "\n" not in err
    assert not (tmp_path / "o").exists()


def test_a_later_file_that_fails_leaves_no_results(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # trajectory 2 is in the first file only: the second fails, and the first's results,
    # written before, stayed behind as if the command had half succeeded
    a = write_traces(tmp_path / "a.parquet", synthetic_traces(3, 60, seed=1))
    b = write_traces(tmp_path / "b.parquet", synthetic_traces(2, 60, seed=2))
    out = tmp_path / "o"
    assert main(["analyze", str(a), str(b), "--example", "2", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "example trajectory 2 is not in the traces [0, 1]" in err and "\n" not in err
    assert not out.exists()
    # (the error named no file: of several, which one lacks the trajectory, or the group)
    assert err.startswith(f"error: trace file {b}: example trajectory 2"), err
    other = GroupSpec.from_sizes(("goal", "rest"), (3, 13))  # (a grouping without wind)
    c = write_traces(tmp_path / "c.parquet", synthetic_traces(2, 60, seed=2, groups=other, lags={}))
    assert main(["analyze", str(a), str(c), "--delta", "wind", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: trace file {c}: delta categories ['wind']"), err
    assert not out.exists()


def test_a_file_given_twice_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = write_traces(tmp_path / "a.parquet", synthetic_traces(1, 30, seed=1))
    (tmp_path / "x").mkdir()
    b = write_traces(tmp_path / "x" / "a.parquet", synthetic_traces(1, 30, seed=2))
    for argv, said in (
        ([str(a), str(a)], f"{a} is given twice; give each trace file once"),  # (it read "two
        ([str(a), str(b)], f"two trace files have the name 'a' ({a} and {b})"),  # files")
    ):
        assert main(["analyze", *argv, "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err.strip()
        assert said in err
        assert not (tmp_path / "o").exists()


def test_a_results_file_in_the_way_writes_no_files_results(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A folder where the second file's table3.csv goes: the first file's results were
    written before the second's write failed, against 'no results behind'."""
    a = write_traces(tmp_path / "a.parquet", synthetic_traces(1, 40, seed=1))
    b = write_traces(tmp_path / "b.parquet", synthetic_traces(1, 40, seed=2))
    out = tmp_path / "o"
    (out / "b" / "table3.csv").mkdir(parents=True)
    assert main(["analyze", str(a), str(b), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "table3.csv" in err and "\n" not in err
    assert not (out / "a").exists()


def test_analyze_records_the_checksum_of_the_file_it_analysed(tmp_path: Path, monkeypatch) -> None:
    """The checksum was taken after the analysis, by reading the file again: a trace file
    replaced meanwhile (a rollout recording it again) left an analysis of the old traces
    marked as of the new file, which the report and pipeline then kept as it."""
    import gatetrace.analysis as A
    from gatetrace._io import sha256_file

    t = write_traces(tmp_path / "t.parquet", synthetic_traces(2, 40, seed=1))
    analysed = sha256_file(t)
    other = write_traces(tmp_path / "other.parquet", synthetic_traces(2, 40, seed=2))
    real = A.analyze_traces

    def then_replaced(traces, config=None):
        other.replace(t)  # (the atomic rename of a writer of the trace file)
        return real(traces, config)

    monkeypatch.setattr(A, "analyze_traces", then_replaced)
    assert main(["analyze", str(t), "--out", str(tmp_path / "o")]) == 0
    meta = json.loads((tmp_path / "o" / "analysis.json").read_text())["meta"]
    assert meta["trace_sha256"] == analysed != sha256_file(t)


def test_report_of_a_missing_trace_file_says_so_first(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # without --out it asked for --out, and with it said the file does not exist
    trace = write_traces(tmp_path / "a.parquet", synthetic_traces(2, [30, 20], seed=1))
    for sources in ([tmp_path / "nope.parquet"], [trace, tmp_path / "nope.parquet"]):
        assert main(["report", *map(str, sources)]) == 2
        err = capsys.readouterr().err
        assert err == f"error: trace file {tmp_path / 'nope.parquet'} does not exist\n", err
    assert main(["report", str(trace)]) == 2
    assert "a report of trace files needs --out" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.parquet"]


def test_analyze_refuses_a_folder_of_other_files_and_replaces_its_own(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # (--out into a pipeline's traces/ or any folder replaced same-named files there silently)
    t = write_traces(tmp_path / "traces" / "unconstrained.parquet", synthetic_traces(2, 60))
    (tmp_path / "traces" / "table3.csv").write_text("mine\n")
    before = sorted(p.name for p in (tmp_path / "traces").iterdir())
    assert main(["analyze", str(t), "--out", str(tmp_path / "traces")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        f"error: {tmp_path / 'traces'} holds files that are not an analysis's (unconstrained."
        "parquet); name a new folder with --out, or an earlier analysis folder (whose results "
        "are replaced)"
    )
    assert sorted(p.name for p in (tmp_path / "traces").iterdir()) == before
    assert (tmp_path / "traces" / "table3.csv").read_text() == "mine\n"
    # an earlier analysis folder (and a hidden file in it) is replaced as before
    out = tmp_path / "an"
    assert main(["analyze", str(t), "--out", str(out)]) == 0
    (out / ".DS_Store").write_text("")
    assert main(["analyze", str(t), "--out", str(out)]) == 0
