"""Training follow-ups: the run folder's checkpoints after a resume from an older checkpoint."""

from __future__ import annotations

import csv
import os
import signal

import pytest
import torch

from gatetrace.errors import GatetraceError
from gatetrace.train import checkpoint as ckpt
from gatetrace.train.config import RunConfig, TrainConfig
from gatetrace.train.toy import ReachVectorEnv
from gatetrace.train.trainer import Trainer
from test_train import SMALL_POLICY, SMALL_PPO

torch.set_num_threads(1)


def _config(updates: int = 8, every: int = 2, keep: int = 5, **changes) -> RunConfig:
    """A toy run of ``updates`` updates of 64 steps, a checkpoint every ``every`` of them."""
    changes = {"summary_freq": 64, **changes}
    train = TrainConfig(
        total_steps=64 * updates, seed=3, checkpoint_interval=64 * every,
        keep_checkpoints=keep, export_onnx=False, **changes,
    )  # fmt: skip
    return RunConfig(SMALL_POLICY, SMALL_PPO, train, preset="test")


def test_a_resume_from_an_older_checkpoint_drops_the_later_ones(tmp_path) -> None:
    # (the resumed run wrote its checkpoints among those of the run it left: the pruning kept
    # the newest by update number, the left run's, and deleted its own; a resume took them)
    run = tmp_path / "run"
    Trainer(ReachVectorEnv(8), _config(keep=2), run).train()
    names = [p.name for p in ckpt.checkpoint_files(run)]
    assert names == ["ckpt_0000006.safetensors", "ckpt_0000008.safetensors"]

    class StoppedEnv(ReachVectorEnv):  # (SIGTERM in the 7th update: a checkpoint at 7)
        calls = 0

        def step(self, actions):
            StoppedEnv.calls += 1
            if StoppedEnv.calls == 3:
                os.kill(os.getpid(), signal.SIGTERM)
            return super().step(actions)

    trainer = Trainer(StoppedEnv(8), _config(keep=2), run)
    trainer.load_checkpoint(run / "checkpoints" / names[0])
    assert trainer.train()["interrupted"]
    kept = [p.name for p in ckpt.checkpoint_files(run)]
    assert kept == ["ckpt_0000006.safetensors", "ckpt_0000007.safetensors"]
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    assert [int(r["step"]) for r in rows] == [64 * k for k in range(1, 8)]


def test_a_resume_whose_metrics_do_not_read_leaves_the_config_as_it_was(tmp_path) -> None:
    # (config.json was rewritten first: it recorded the new end of a resume that never began,
    # beside the model of the old end, which then read as a run extended and stopped short)
    run = tmp_path / "run"
    Trainer(ReachVectorEnv(8), _config(updates=4), run).train()
    before = (run / "config.json").read_bytes()
    (run / "metrics.csv").write_bytes(b"garbage\x00\xff\n")
    trainer = Trainer(ReachVectorEnv(8), _config(updates=6), run)
    trainer.load_checkpoint(ckpt.latest_checkpoint(run))
    with pytest.raises(GatetraceError, match=r"metrics.csv is not a metrics table of this run"):
        trainer.train()
    assert (run / "config.json").read_bytes() == before


def test_a_checkpoint_inside_a_summary_period_closes_it_with_a_row(tmp_path) -> None:
    # (docs/training.md said one row per summary period; a checkpoint between two rows closes
    # the period too, so that the run resumed from it logs the same rows)
    config = _config(updates=8, every=3, summary_freq=128)
    Trainer(ReachVectorEnv(8), config, tmp_path / "run").train()
    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert [int(r["step"]) for r in rows] == [128, 192, 256, 384, 512]


@pytest.mark.parametrize("step", ["inf", "nan", "64.5", "1e400"])
def test_a_metrics_step_that_is_no_whole_number_is_one_error_on_resume(tmp_path, step) -> None:
    # (an infinite step was an OverflowError's traceback, and 64.5 was taken for 64)
    from gatetrace.train.metrics import MetricsWriter

    (tmp_path / "metrics.csv").write_text(f"step,episodes\n64,1\n{step},2\n")
    with pytest.raises(GatetraceError, match=rf"is not a metrics table of this run.*{step}"):
        MetricsWriter(tmp_path, resume_step=64)


def test_train_refuses_a_folder_of_tensorboard_logs_without_a_run(tmp_path, capsys) -> None:
    # (the new run wrote its events among them, and TensorBoard showed the two as one run)
    from gatetrace.cli import main

    out = tmp_path / "mine"
    (out / "tb").mkdir(parents=True)
    (out / "tb" / "events.out.tfevents.1.host").write_bytes(b"theirs")
    short = ["--env-preset", "small", "--total-steps", "4096", "--no-progress"]
    assert main(["train", "--out", str(out), *short]) == 2
    assert capsys.readouterr().err == (
        f"error: {out} holds TensorBoard logs ({out / 'tb'}) but no run (no config.json); the "
        "run would write its own among them: give --out a new or empty folder\n"
    )
    assert [p.name for p in (out / "tb").iterdir()] == ["events.out.tfevents.1.host"]
    # an empty tb folder holds nothing to mix with
    (out / "tb" / "events.out.tfevents.1.host").unlink()
    from gatetrace.commands.train import _refuse_files_a_run_writes

    _refuse_files_a_run_writes(out)


def test_a_run_folder_that_is_a_file_or_below_one_is_one_error(tmp_path) -> None:
    # (each was an OSError of the folder's mkdir: FileExistsError, NotADirectoryError)
    (tmp_path / "afile").write_text("mine")
    for where in (tmp_path / "afile", tmp_path / "afile" / "run"):
        trainer = Trainer(ReachVectorEnv(8), _config(updates=1), where)
        with pytest.raises(GatetraceError, match=r"^cannot write into .*: .*is a file, not"):
            trainer.train()
    assert (tmp_path / "afile").read_text() == "mine"


def test_stop_at_eval_stops_at_the_update_whose_row_evaluated_at_reach_1(tmp_path) -> None:
    # (the reach's rise to 1 at an update without a row stopped the run there, on the
    # evaluation of a row at reach 0.75, of the policy of two updates before)
    from test_train import _ReachWithCurriculum

    train = _config(updates=40, every=10**6, summary_freq=64 * 4).train.replace(
        curriculum=True, curriculum_start=0.5, curriculum_step=0.25, curriculum_threshold=0.0,
        rolling_window=5, eval_episodes=4, stop_at_eval=0.0,
    )  # fmt: skip
    config = RunConfig(SMALL_POLICY, SMALL_PPO, train, preset="test")
    env = _ReachWithCurriculum(8)
    summary = Trainer(env, config, tmp_path / "run", eval_env=_ReachWithCurriculum(4)).train()
    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    reach = [float(r["Curriculum/Start Reach"]) for r in rows]
    assert summary["stopped_early"] and env.levels[-1] == 1.0
    assert [int(r["step"]) for r in rows] == [256, 512] and reach == [0.75, 1.0]
    assert summary["updates"] == 8


def test_stop_at_eval_stops_at_a_checkpoints_row_that_reaches_it(tmp_path) -> None:
    # (a checkpoint inside a summary period closes it with a row and its evaluation; the stop
    # came one update later, after the checkpoint and an update of a policy not evaluated)
    config = _config(updates=8, every=3, summary_freq=64 * 4, eval_episodes=4, stop_at_eval=0.0)
    summary = Trainer(
        ReachVectorEnv(8), config, tmp_path / "run", eval_env=ReachVectorEnv(4)
    ).train()
    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert summary["stopped_early"] and summary["updates"] == 3
    assert [int(r["step"]) for r in rows] == [192]
    assert [p.name for p in ckpt.checkpoint_files(tmp_path / "run")] == ["ckpt_0000003.safetensors"]
