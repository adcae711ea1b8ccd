"""The whole pipeline on the small city with a tiny budget: every stage's product appears, a
finished stage is kept on a second run, and one stage reruns alone from its inputs."""

from __future__ import annotations

import pytest

from gatetrace.errors import GatetraceError
from gatetrace.pipeline import Budget, run_pipeline

TINY = Budget("tiny", preset="cpu", pretrained=False, total_steps=4096, trajectories=2,
              env_preset="small")  # fmt: skip


@pytest.fixture(scope="module")
def pipeline_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipe")
    lines: list[str] = []
    report = run_pipeline(out, TINY, variants=("ungated", "unconstrained"), progress=False,
                          echo=lines.append)  # fmt: skip
    return out, report, lines


def test_every_stage_writes_its_product(pipeline_dir):
    out, report, _ = pipeline_dir
    for v in ("ungated", "unconstrained"):
        assert (out / "train" / v / "model.safetensors").is_file()
        assert (out / "train" / v / "metrics.csv").is_file()
        assert (out / "traces" / f"{v}.parquet").is_file()
        assert (out / "analysis" / v / "analysis.json").is_file()
    assert report == out / "report" / "report.html"
    html = report.read_text()
    assert "unconstrained" in html and "ungated" in html
    assert (out / "report" / "report.md").is_file()


def test_second_run_keeps_finished_products(pipeline_dir):
    out, _, _ = pipeline_dir
    trace = out / "traces" / "unconstrained.parquet"
    before = trace.stat().st_mtime_ns
    lines: list[str] = []
    run_pipeline(out, TINY, variants=("unconstrained",), stages=("train", "rollout"),
                 progress=False, echo=lines.append)  # fmt: skip
    assert any("finished run kept" in s for s in lines)
    # rollout was named explicitly, so it reruns from the kept model
    assert trace.stat().st_mtime_ns != before


def test_stage_without_its_input_is_a_clear_error(tmp_path):
    with pytest.raises(GatetraceError, match="run the rollout stage first"):
        run_pipeline(tmp_path, TINY, stages=("analyze",), progress=False)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"budget": "huge"}, "budget must be one of"),
        ({"stages": ("fly",)}, "stages must be among"),
        ({"variants": ("gated",)}, "variants must be among"),
        ({"threads": 0}, "threads must be"),
    ],
)
def test_bad_arguments_are_refused(tmp_path, kwargs, needle):
    args = {"budget": TINY, **kwargs}
    with pytest.raises(GatetraceError, match=needle):
        run_pipeline(tmp_path, **args)
