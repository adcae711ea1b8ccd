"""The shipped pretrained runs load, match their variant and settings, and carry their logs."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from gatetrace.errors import GatetraceError
from gatetrace.pipeline import VARIANTS
from gatetrace.train.pretrained import load_pretrained, pretrained_run


@pytest.mark.parametrize("variant", VARIANTS)
def test_pretrained_run_loads_and_matches_its_variant(variant):
    run = pretrained_run(variant)
    policy, config = load_pretrained(variant)
    assert config.variant == variant
    stored = json.loads((run / "config.json").read_text())
    assert stored["preset"] == "cpu"
    assert stored["env"]["resolved"]["wind"] == "field"  # the built-in city, building-shaped wind
    summary = json.loads((run / "summary.json").read_text())
    assert summary["variant"] == variant and not summary["interrupted"]
    # finished: at its end, or stopped at its early-stop rolling success rate
    if summary["stopped_early"]:
        assert summary["success_rolling_rate"] >= stored["train"]["stop_at_rolling"]
    else:
        assert summary["env_steps"] >= stored["train"]["total_steps"]
    with (run / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert rows and int(rows[-1]["step"]) == summary["env_steps"]
    assert {"Environment/Cumulative Reward", "Losses/Value Loss"} <= set(rows[0])
    out = policy(torch.zeros(2, 16), policy.initial_state(2), torch.ones(2))
    assert torch.isfinite(out.value).all()
    if variant == "ungated":
        assert torch.all(out.gates == 1)
    else:
        assert torch.all((out.gates > 0) & (out.gates < 1))


def test_unknown_variant_is_refused():
    with pytest.raises(GatetraceError, match="variant must be one of"):
        pretrained_run("gated")


@pytest.mark.parametrize("variant", VARIANTS)
def test_pretrained_files_agree_with_each_other(variant):
    # the model file is of the current format, records the run's config.json, and the shipped
    # model.onnx is the same network (the ONNX step against the torch step)
    ort = pytest.importorskip("onnxruntime")
    from safetensors import safe_open

    from gatetrace.train.checkpoint import MODEL_FORMAT, read_file

    run = pretrained_run(variant)
    with safe_open(str(run / "model.safetensors"), framework="pt") as f:
        assert f.metadata()["format_version"] == "2"
    _, meta = read_file(run / "model.safetensors", MODEL_FORMAT)
    assert meta["run"] == json.loads((run / "config.json").read_text())
    policy, config = load_pretrained(variant)
    gen = torch.Generator().manual_seed(0)
    obs = torch.rand(5, 16, generator=gen) * 2 - 1
    zero = np.zeros((config.lstm_layers, 5, config.lstm_hidden), np.float32)
    sess = ort.InferenceSession(str(run / "model.onnx"))
    names = [o.name for o in sess.get_outputs()]
    got = dict(zip(names, sess.run(None, {"obs": obs.numpy(), "h": zero, "c": zero}), strict=True))
    with torch.no_grad():
        ref = policy(obs, policy.initial_state(5))
    for name in ("logits", "value", "gates", "shares"):
        want = getattr(ref, name).numpy()
        np.testing.assert_allclose(got[name], want, atol=1e-5, rtol=1e-4, err_msg=name)
