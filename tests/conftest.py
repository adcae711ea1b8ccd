"""Shared test settings.

Hypothesis runs derandomized (the same examples on every machine) and without per-example
deadlines, because CI machines are shared and JIT compilation makes first examples slow.

The learning test's training (one thread, about 2 minutes of CPU) starts in a child process
as soon as the session knows it has other tests too, so it runs on the core the rest of the
suite leaves idle (see ``test_train_learning.py``); the child ends with the session.

The session's city and wind caches (``GATETRACE_CACHE``) are in a folder of its own, removed at
its end, so a test run neither reads what earlier runs or the user's own work left in
``~/.cache/gatetrace`` nor writes there (tests that need a cache of their own set theirs).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from hypothesis import settings

settings.register_profile("gatetrace", deadline=None, derandomize=True, max_examples=50)
settings.load_profile("gatetrace")

LEARNING = Path(__file__).with_name("test_train_learning.py")


def pytest_configure(config) -> None:
    cache = tempfile.mkdtemp(prefix="gatetrace-test-cache-")
    config.gatetrace_cache = (cache, os.environ.get("GATETRACE_CACHE"))
    os.environ["GATETRACE_CACHE"] = cache  # (the learning child and the CLI tests inherit it)


def pytest_collection_finish(session) -> None:
    learning = [i for i in session.items if Path(i.path) == LEARNING]
    if not learning or len(learning) == len(session.items) or session.config.option.collectonly:
        return
    out = Path(tempfile.mkdtemp(prefix="gatetrace-learning-"))
    with open(out / "log.txt", "wb") as log:
        proc = subprocess.Popen(
            [sys.executable, str(LEARNING), str(out / "result.json"), str(out / "run")],
            stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
    session.config.learning_child = (proc, out)


def pytest_unconfigure(config) -> None:
    child = getattr(config, "learning_child", None)
    if child is not None:
        proc, out = child
        if proc.poll() is None:  # (the session stopped before the learning test waited)
            proc.kill()
            proc.wait()
        shutil.rmtree(out, ignore_errors=True)
    cache = getattr(config, "gatetrace_cache", None)
    if cache is not None:
        path, before = cache
        if before is None:
            os.environ.pop("GATETRACE_CACHE", None)
        else:
            os.environ["GATETRACE_CACHE"] = before
        shutil.rmtree(path, ignore_errors=True)


@pytest.fixture
def geojson_site(tmp_path):
    """``write(boxes, name="site.geojson")``: a GeoJSON file in local metres of box buildings
    ``(x0, y0, x1, y1, height_m)`` under ``tmp_path``; returns its path."""

    def write(boxes, name="site.geojson"):
        features = [
            {
                "type": "Feature",
                "properties": {"height": h},
                "geometry": {
                    "type": "Polygon",
                    "coordinates": [[[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]],
                },
            }
            for x0, y0, x1, y1, h in boxes
        ]
        path = tmp_path / name
        path.write_text(json.dumps({"type": "FeatureCollection", "features": features}))
        return path

    return write


class Race:
    """Two writers of one product at once: the first (the test's thread) pauses where its
    patched step calls :meth:`pause`, until the second (run in a thread by :meth:`run`, once
    the first has paused) has ended or half a second has passed."""

    def __init__(self) -> None:
        import threading

        self.first = threading.current_thread()
        self.paused, self.second_done = threading.Event(), threading.Event()

    def pause(self) -> None:
        import threading

        if threading.current_thread() is self.first and not self.paused.is_set():
            self.paused.set()
            self.second_done.wait(0.5)

    def run(self, first, second) -> list[BaseException]:
        """``first()`` here and ``second()`` in a thread; the exceptions of the second."""
        import threading

        errors: list[BaseException] = []

        def go() -> None:
            try:
                self.paused.wait(5)
                second()
            except BaseException as exc:
                errors.append(exc)
            finally:
                self.second_done.set()

        t = threading.Thread(target=go)
        t.start()
        try:
            first()
        finally:
            t.join(10)
        return errors


@pytest.fixture
def race() -> Race:
    """A :class:`Race` of two writers, the test's thread the first."""
    return Race()


@pytest.fixture
def blank_alignment_figures(monkeypatch) -> None:
    """The report's alignment figures (Figs. 9–12, most of a report's time: about a second
    each) written as empty files, for tests of a report's tables, text and bookkeeping rather
    than its pictures; the figures themselves are drawn by the tests of ``figures.py`` and of
    the rendered report."""
    import gatetrace.report.report as report

    def alignment_figure(*args, **_kw):
        path = args[6]
        path.write_bytes(b"")
        return path

    monkeypatch.setattr(report.F, "alignment_figure", alignment_figure)
