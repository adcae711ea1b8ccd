"""Deterministic under a seed on the CPU: the products of a seeded call are the same in a fresh
process, whatever Python's hash seed, and on a fresh numba cache as on a warm one."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numba
import pytest
import torch

SRC = str(Path(__file__).resolve().parents[1] / "src")


def _other_seed() -> int:
    """A hash seed other than this process's (where it was given one)."""
    return 2 if os.environ.get("PYTHONHASHSEED") == "1" else 1


def _here_and_fresh(script: str, **env_vars: str) -> tuple[str, str]:
    """``script``'s stdout in this process and in a fresh interpreter of this gatetrace with
    ``env_vars`` set, the two side by side (torch's thread count kept here)."""
    path = os.environ.get("PYTHONPATH")
    env = {**os.environ, **env_vars, "PYTHONPATH": os.pathsep.join(filter(None, (SRC, path)))}
    child = subprocess.Popen(
        [sys.executable, "-c", script], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    threads = torch.get_num_threads()
    try:
        with contextlib.redirect_stdout(io.StringIO()) as here:
            exec(script, {})
        out, err = child.communicate(timeout=300)
    finally:
        torch.set_num_threads(threads)
        if child.poll() is None:
            child.kill()
            child.communicate()
    assert child.returncode == 0, err
    return here.getvalue(), out


_SOLVE = """
import hashlib
import numpy as np
from gatetrace.wind.solver import SolverConfig, build_lattice, solve_direction
cfg = SolverConfig(resolution=8.0, margin=24.0, sponge=24.0, min_top=96.0, store_height=64.0,
                   u_top=0.05, surround="open")
hm = np.zeros((80, 80))
hm[30:50, 30:50] = 40.0
hm[10:20, 55:70] = 25.0
r = solve_direction(build_lattice(hm, 2.0, cfg), 30.0, max_steps=20)
print(hashlib.sha256(r.mean.tobytes() + r.rms.tobytes()).hexdigest())
"""


def test_a_wind_solve_on_a_fresh_numba_cache_is_that_of_a_warm_one(tmp_path: Path) -> None:
    # numba ran the step kernel it had just compiled from another build of its loop than the
    # one it caches: the first wind build of an install solved other fields (float32's last
    # place from the second step on) than every later one
    cache = tmp_path / "numba"
    warm, fresh = _here_and_fresh(_SOLVE, NUMBA_CACHE_DIR=str(cache))  # (there: it compiles)
    assert any(cache.rglob("*.nbi"))
    assert fresh == warm


#: Each product of a seeded call, as a digest: the cities (the seeded Manhattan-like one, the
#: small one's grids, a GeoJSON site), an episode of a fixed action sequence in the small env and
#: in the default one with gusts, synthetic traces and their analysis files, a rollout of
#: sampled actions, two PPO updates and the scripted pilot's demonstrations.
_PRODUCTS = """
import hashlib, json, tempfile
from pathlib import Path
import numpy as np
import numba
import pytest
import torch

torch.set_num_threads(1)
out = {}


def h(*arrays):
    d = hashlib.sha256()
    for a in arrays:
        d.update(a if isinstance(a, bytes) else np.ascontiguousarray(a).tobytes())
    return d.hexdigest()


from gatetrace.city.geojson import city_from_geojson
from gatetrace.city.grid import build_grid
from gatetrace.city.manhattan import manhattan_city, small_city

out["manhattan"] = manhattan_city().digest()
g = build_grid(small_city(), use_cache=False)
out["small grid"] = h(g.height, g.clearance)
boxes = [(100, 100, 180, 160, 40), (150, 140, 260, 300, 25), (400, 420, 480, 520, 90)]
features = [
    {"type": "Feature", "properties": {"height": z, "name": f"b{i}"},
     "geometry": {"type": "Polygon", "coordinates": [[[a, b], [c, b], [c, d], [a, d], [a, b]]]}}
    for i, (a, b, c, d, z) in enumerate(boxes)
]
out["geojson"] = city_from_geojson(
    {"type": "FeatureCollection", "features": features}, size_m=600.0
).digest()

from gatetrace.env import UrbanDroneEnv
from gatetrace.env.config import env_preset

for name, cfg in (
    ("small", env_preset("small")),
    ("default with gusts", env_preset("default").replace(wind_options={"gusts": True})),
):
    env = UrbanDroneEnv(cfg)
    obs, info = env.reset(seed=7)
    rows = [obs]
    for a in np.random.default_rng(0).integers(0, 3, (25, 3)):
        obs, r, term, trunc, info = env.step(a)
        rows += [obs, np.array([r, term, trunc], dtype=np.float64)]
        if term or trunc:
            break
    out["env " + name] = h(*rows)

from gatetrace.analysis.protocol import analyze_traces, write_results
from gatetrace.trace import write_traces
from gatetrace.trace.synthetic import synthetic_traces

d = Path(tempfile.mkdtemp())
tr = synthetic_traces(3, [60, 50, 40], seed=2, lags={"wind": 3}, common_mode=0.3)
out["synthetic"] = h(write_traces(d / "s.parquet", tr).read_bytes())
write_results(analyze_traces(tr), d / "an")
out["analysis"] = {p.name: h(p.read_bytes()) for p in sorted((d / "an").iterdir())}

from gatetrace.policy import GroupGatedPolicy, policy_preset
from gatetrace.trace.rollout import RolloutConfig, rollout

tiny = dict(embed_large=8, embed_small=4, gate_hidden=8, fusion_width=16, raw_width=16,
            trunk_width=16, lstm_hidden=8)
torch.manual_seed(0)
net = GroupGatedPolicy(policy_preset("cpu").replace(**tiny)).eval()
t = rollout(net, "small", RolloutConfig(trajectories=2, deterministic=False, seed=4, max_steps=30))
out["rollout"] = h(write_traces(d / "r.parquet", t).read_bytes())

from gatetrace.train.config import PPOConfig, RunConfig, TrainConfig
from gatetrace.train.toy import TOY_GROUPS, ReachVectorEnv
from gatetrace.train.trainer import Trainer

ppo = PPOConfig(buffer_size=64, batch_size=32, time_horizon=8, sequence_length=4)
run = RunConfig(
    policy_preset("cpu", groups=TOY_GROUPS).replace(**tiny), ppo,
    TrainConfig(total_steps=128, seed=3, summary_freq=64, checkpoint_interval=128,
                export_onnx=False),
    preset="test",
)
trainer = Trainer(ReachVectorEnv(ppo.num_envs), run, d / "run")
trainer._start_segment()
for _ in range(2):
    trainer.collect()
    trainer.update()
out["ppo"] = h(*[v.numpy() for v in trainer.policy.state_dict().values()])

from gatetrace.train.demos import record_scripted, save_demos

demos = record_scripted("small", episodes=1, seed=1, preference_aware=True)
out["demos"] = h(save_demos(d / "d.npz", demos).read_bytes())
print(json.dumps(out, sort_keys=True))
"""


def test_seeded_products_are_the_same_whatever_the_hash_seed() -> None:
    # a fresh interpreter of another hash seed against this process (the small city's grids
    # are built in each; the default city's may come from the session's cache)
    here, there = map(json.loads, _here_and_fresh(_PRODUCTS, PYTHONHASHSEED=str(_other_seed())))
    assert len(there) == 10 and len(there["analysis"]) == 12
    assert there == here


@contextlib.contextmanager
def _numba_threads(n: int) -> Iterator[None]:
    before = numba.get_num_threads()
    numba.set_num_threads(n)
    try:
        yield
    finally:
        numba.set_num_threads(before)


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs two numba threads")
def test_the_wind_solver_and_the_analysis_give_the_same_bits_on_any_thread_count(
    tmp_path: Path,
) -> None:
    # as docs/wind.md and docs/analysis.md say (the library's fields, the analysis files)
    from gatetrace.analysis.protocol import analyze_traces, write_results
    from gatetrace.trace.synthetic import synthetic_traces

    tr = synthetic_traces(3, [80, 60, 70], seed=5, lags={"wind": 2, "distance": 4})
    solved, files = [], []
    for n in (1, 2):
        with _numba_threads(n), contextlib.redirect_stdout(io.StringIO()) as out:
            exec(_SOLVE, {})
            write_results(analyze_traces(tr), tmp_path / str(n))
        solved.append(out.getvalue())
        files.append({p.name: p.read_bytes() for p in sorted((tmp_path / str(n)).iterdir())})
    assert solved[0] == solved[1] and len(files[0]) == 12 and files[0] == files[1]


def test_rollout_and_evaluate_give_the_same_flights_on_one_and_two_threads(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # docs/traces.md: the tables of a rollout are equal and only extra.torch_threads differs,
    # and a plain evaluation writes the same JSON
    import pyarrow.parquet as pq

    from gatetrace._threads import set_compute_threads
    from gatetrace.cli import main
    from gatetrace.train.pretrained import pretrained_run

    run = str(pretrained_run("unconstrained"))
    before = torch.get_num_threads()
    tables, results = [], []
    try:
        for n in ("1", "2"):
            trace, result = tmp_path / f"t{n}.parquet", tmp_path / f"e{n}.json"
            assert main(["rollout", run, "--env", "small", "--trajectories", "3", "--sample",
                         "--threads", n, "--no-progress", "-o", str(trace)]) == 0  # fmt: skip
            assert main(["evaluate", run, "--episodes", "2", "--env", "small", "--threads", n,
                         "--no-progress", "--json", str(result)]) == 0  # fmt: skip
            tables.append(pq.read_table(trace))
            results.append(result.read_bytes())
    finally:
        set_compute_threads(before)
    capsys.readouterr()
    assert tables[0].num_rows > 3 and tables[0].equals(tables[1])
    meta = [json.loads(t.schema.metadata[b"gatetrace"]) for t in tables]
    assert [m["extra"].pop("torch_threads") for m in meta] == [1, 2] and meta[0] == meta[1]
    assert results[0] == results[1]


def test_the_kernels_are_warmed_once_and_only_where_numba_compiles(monkeypatch) -> None:
    import gatetrace.wind.solver as S

    def plain(*args):  # (a kernel under NUMBA_DISABLE_JIT: no dispatcher, no signatures)
        raise AssertionError

    children = []
    monkeypatch.setattr(S.subprocess, "run", lambda *a, **k: children.append(a))
    monkeypatch.setattr(S, "_kernels_warmed", False)
    monkeypatch.setattr(S.K, "step", plain)
    monkeypatch.setattr(S.K, "velocity", plain)
    S._kernels_from_cache()  # (was an AttributeError)
    assert children == [] and not S._kernels_warmed
    monkeypatch.undo()
    monkeypatch.setattr(S.subprocess, "run", lambda *a, **k: children.append(a))
    monkeypatch.setattr(S, "_kernels_warmed", False)

    class Unloaded:  # (a dispatcher that has compiled nothing yet)
        signatures = ()

    monkeypatch.setattr(S.K, "step", Unloaded())
    monkeypatch.setattr(S.K, "velocity", Unloaded())
    S._kernels_from_cache()
    S._kernels_from_cache()
    assert len(children) == 1 and S._kernels_warmed
