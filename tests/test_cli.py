"""The command line turns bad input into one line and a non-zero exit, with no traceback."""

import subprocess
import sys

from gatetrace.cli import main


def test_help_exits_zero(capsys):
    assert main(["--help"]) == 0
    assert "run" in capsys.readouterr().out


def test_gatetrace_error_is_one_line_and_exit_2(capsys):
    assert main(["run", "--budget", "nope"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == "error: budget must be one of quick, full, paper, got 'nope'"


def test_usage_error_exits_2_without_traceback(capsys):
    assert main(["run", "--no-such-option"]) == 2
    assert "Traceback" not in capsys.readouterr().err


def test_console_script_exit_status():
    proc = subprocess.run(
        [sys.executable, "-m", "gatetrace.cli", "run", "--stage", "fly"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "stages must be among train, rollout, analyze, report" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_analyze_names_a_folder_and_a_file_in_the_way(tmp_path, capsys):
    from gatetrace.trace.schema import write_traces
    from gatetrace.trace.synthetic import synthetic_traces

    assert main(["analyze", str(tmp_path)]) == 2
    assert "is a folder, not a trace file" in capsys.readouterr().err
    trace = write_traces(tmp_path / "t.parquet", synthetic_traces(2, [30, 20], seed=1))
    (tmp_path / "afile").write_text("keep")
    assert main(["analyze", str(trace), "-o", str(tmp_path / "afile")]) == 2
    assert "afile: it is a file, not a folder" in capsys.readouterr().err
    assert main(["analyze", str(trace), "-o", str(tmp_path / "afile" / "sub")]) == 2
    err = capsys.readouterr().err
    assert "afile is a file, not a folder" in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "t.parquet"]
