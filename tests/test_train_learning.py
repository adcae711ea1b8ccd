"""A real learning test: recurrent PPO must learn the small city's task in minutes of CPU.

The ``small`` env preset is the urban-drone task itself (SPEC §4: 3-D flight between two
corners of a city with buildings, wind, the full reward and the hold at the target) on an easy
256 m city. The untrained policy hardly ever succeeds there (its first 200 episodes); the trained
one must reach a 90 % success rate over 100 consecutive episodes within 2.5M env steps. This seed
gets there after about 1M steps: under 2 minutes of CPU time on one core (2.5 minutes of wall
clock on a loaded 2-core machine).
Deterministic under its seed on one thread.

The training is one thread from start to end, and the rest of the suite keeps about one core
busy: when other tests are collected with it, ``conftest.py`` starts it at the session's start
in a child process (``python tests/test_train_learning.py RESULT RUN``) and the test checks the
result that child wrote; run alone, the test trains in its own process. The same training and
the same checks either way.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import threading
import time
from pathlib import Path

import numpy as np


def learn(run: Path) -> dict:
    """Train the run; its summary and every finished episode's outcome (1 success, else 0)."""
    from gatetrace.train.envs import make_vector_env, urban_success
    from gatetrace.train.run import build_run_config
    from gatetrace.train.trainer import Trainer

    config = build_run_config(
        variant="unconstrained",
        preset="cpu",
        seed=0,
        total_steps=2_500_000,
        env_preset="small",
        stop_at_rolling=0.9,
        summary_freq=204_800,
        checkpoint_interval=10**9,
        threads=1,
        export_onnx=False,
    )
    env = make_vector_env(config.env, config.ppo.num_envs)
    trainer = Trainer(env, config, run, success_fn=urban_success)
    summary = trainer.train()
    return {"summary": summary, "outcomes": [float(o) for o in trainer.tracker.outcomes]}


def test_recurrent_ppo_learns_the_small_city(tmp_path, request) -> None:
    child = getattr(request.config, "learning_child", None)
    if child is None:
        result = learn(tmp_path / "run")
    else:
        proc, out = child
        proc.wait()
        assert proc.returncode == 0, (out / "log.txt").read_text()
        result = json.loads((out / "result.json").read_text())
    summary = result["summary"]
    outcomes = np.asarray(result["outcomes"], dtype=float)
    assert outcomes[:200].mean() < 0.05, "the untrained policy should hardly ever succeed"
    assert summary["stopped_early"], summary
    assert summary["success_rolling_rate"] >= 0.9, summary
    assert outcomes[-100:].mean() >= 0.9


def _end_with_the_parent(parent: int, folder: Path) -> None:
    while os.getppid() == parent:  # a test session killed outright leaves no training behind
        time.sleep(1.0)
    shutil.rmtree(folder, ignore_errors=True)
    os._exit(1)


if __name__ == "__main__":  # the child that conftest.py starts: RESULT RUN
    folder = Path(sys.argv[1]).parent  # (the session's folder for this child)
    threading.Thread(target=_end_with_the_parent, args=(os.getppid(), folder), daemon=True).start()
    result = learn(Path(sys.argv[2]))
    Path(sys.argv[1]).write_text(json.dumps(result, default=float), encoding="utf-8")
