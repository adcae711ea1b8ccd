"""``gatetrace demo``: build the default city and fly the scripted baseline through it."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def _check_own_summary(path: Path) -> None:
    """Refuse a ``summary.json`` in the way that is not an earlier demo's: `demo --out RUN_DIR`
    replaced a training run's summary with the demo's."""
    from gatetrace._io import existing_json
    from gatetrace.errors import GatetraceError

    exists, data = existing_json(path)
    if exists and not (
        isinstance(data, dict) and data.get("picture") == "demo.png" and "episodes" in data
    ):
        raise GatetraceError(
            f"{path} is not the summary of an earlier demo (a training run's, or another "
            "file's), which the demo's would replace; give --out a folder of its own"
        )


def register(app: typer.Typer) -> None:
    """Add ``demo`` to the main app."""

    @app.command("demo")
    def demo(
        out: Annotated[
            Path, typer.Option("--out", help="Folder for the picture and summary.")
        ] = Path("out/demo"),
        config: Annotated[
            str,
            typer.Option(
                "--config", "--env-preset", help="Env preset: default or small (as train's)."
            ),
        ] = "default",
        city: Annotated[
            str | None, typer.Option("--city", help="Override the city (name or GeoJSON file).")
        ] = None,
        seed: Annotated[int, typer.Option("--seed", help="Seed of the first episode.")] = 0,
        episodes: Annotated[int, typer.Option("--episodes", min=1, max=1000, help="Episodes.")] = 3,
        env_set: Annotated[
            list[str] | None,
            typer.Option(
                "--env-set",
                help="Override an EnvConfig field, FIELD=JSON (repeatable, as train's).",
            ),
        ] = None,
        progress: Annotated[bool, typer.Option(help="Show a progress bar on stderr.")] = True,
    ) -> None:
        """Fly the scripted baseline pilot; write demo.png and summary.json to OUT."""
        import numpy as np
        from rich.console import Console
        from rich.progress import track

        from gatetrace import __version__
        from gatetrace._fields import check_seed
        from gatetrace._io import atomic_write_json, check_writable_file, output_lock
        from gatetrace._progress import progress_shown
        from gatetrace.city.plot import save_city_picture
        from gatetrace.commands._site import say_city_notes, say_if_library_builds
        from gatetrace.commands.train import assignments
        from gatetrace.env import OUTCOME_NAMES, REWARD_COMPONENTS, UrbanDroneEnv, env_preset
        from gatetrace.env.pilot import ScriptedPilot
        from gatetrace.errors import GatetraceError

        check_seed(seed, episodes)
        for name in ("demo.png", "summary.json"):  # before the episodes are flown
            check_writable_file(out / name)
        _check_own_summary(out / "summary.json")

        # (a GeoJSON --city without heights, or in a CRS of its own, needs the env's geojson_*
        # settings, which the demo could not be given: its error named options it lacked)
        overrides = assignments("--env-set", env_set)
        if city is not None:
            if "city" in overrides:
                raise GatetraceError("--city and --env-set city=… name the city twice; give one")
            overrides["city"] = city
        cfg = env_preset(config, **overrides)
        site = say_city_notes(cfg)  # (how a GeoJSON site was read)
        say_if_library_builds(cfg, site)  # before minutes of solving
        env = UrbanDroneEnv(cfg)
        b = env.batch
        pilot = ScriptedPilot(b.grid, cfg.v_max_mps, cfg.dt_s)
        rows, first_path, first_target = [], None, None
        flights = track(
            range(episodes),
            description="flying the scripted pilot",
            disable=not progress_shown(progress),
            console=Console(stderr=True),  # (stdout: the result line alone)
        )
        for ep in flights:
            _, info = env.reset(seed=seed + ep)
            pilot.plan(info["position"], info["target"])
            path = [info["position"]]
            comps = np.zeros(len(REWARD_COMPONENTS))
            covered = [float(info["coverage"])]
            min_clear = float(info["clearance"])
            done = False
            while not done:
                _, _, te, tr, info = env.step(pilot.act(info["position"], info["wind"]))
                done = te or tr
                path.append(info["position"])
                comps += info["reward_components"]
                covered.append(float(info["coverage"]))
                min_clear = min(min_clear, float(info["clearance"]))
            if first_path is None:
                first_path, first_target = np.array(path), info["target"]
            rows.append(
                {
                    "episode": ep,
                    "seed": seed + ep,
                    "outcome": OUTCOME_NAMES[int(info["outcome"])],
                    "steps": int(info["elapsed_steps"]),
                    "flight_time_s": float(info["elapsed_steps"]) * cfg.dt_s,
                    "omega0": float(info["preference"][0]),
                    "return": float(comps.sum()),
                    "reward_components": dict(
                        zip(REWARD_COMPONENTS, map(float, comps), strict=True)
                    ),
                    "coverage_fraction": float(np.mean(covered)),
                    "min_clearance_m": min_clear,
                    "path_length_m": float(
                        np.linalg.norm(np.diff(np.array(path), axis=0), axis=1).sum()
                    ),
                }
            )
        picture = out / "demo.png"
        n_succ = sum(r["outcome"] == "success" for r in rows)
        summary = {
            "gatetrace_version": __version__,
            "config": cfg.to_dict(),
            "city": {
                "name": b.city.name,
                "digest": b.city.digest(),
                "buildings": len(b.city.buildings),
                "notes": list(b.city.notes),
            },
            "policy": "scripted shortest-street-path pilot (gatetrace.env.pilot)",
            "episodes": rows,
            "success_rate": n_succ / len(rows),
            "picture": picture.name,
        }
        # the picture and its summary as a pair: another demo writing into the folder at once
        # waits (its picture stood beside this one's summary)
        with output_lock(out / "summary.json"):
            save_city_picture(
                b.grid,
                picture,
                first_path[0],
                first_target,
                path=first_path,
                title=f"{b.city.name}: scripted pilot, episode 0 ({rows[0]['outcome']})",
            )
            atomic_write_json(out / "summary.json", summary)
        typer.echo(
            f"{n_succ}/{len(rows)} episodes succeeded; wrote {picture} and {out / 'summary.json'}"
        )
