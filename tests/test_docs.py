"""The Python that the docs show names what the package has, with arguments it takes, and
the command lines they show name options that their commands have.

Running every snippet needs trained runs and pipeline folders (minutes); these checks read
them instead: each import of a snippet resolves, each call of what it imports binds to the
callee's signature, and each ``gatetrace.module.name(...)`` of the prose resolves and fits."""

from __future__ import annotations

import ast
import importlib
import inspect
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAGES = [*sorted((ROOT / "docs").glob("*.md")), ROOT / "README.md"]


def _snippets() -> list[tuple[str, str]]:
    """``(page, code)`` of every ```python block that imports from gatetrace (the others list
    an interface, e.g. docs/env.md's wind API, and are not code to run)."""
    return [
        (page.name, code)
        for page in PAGES
        for code in re.findall(r"```python\n(.*?)```", page.read_text("utf-8"), re.S)
        if re.search(r"^\s*(from|import) gatetrace", code, re.M)
    ]


def _resolve(dotted: str):
    """The object that a dotted name ``gatetrace.a.b.c`` names (its longest module, then
    attributes); AttributeError where it has none."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for p in parts[i:]:
            obj = getattr(obj, p)
        return obj
    raise ImportError(dotted)


def _misfit(obj, call: ast.Call) -> str | None:
    """Why ``call`` does not fit ``obj``'s signature, or None."""
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):  # (a builtin without one)
        return None
    if any(isinstance(a, ast.Starred) for a in call.args) or any(
        k.arg is None for k in call.keywords
    ):
        return None
    try:
        sig.bind(*call.args, **{k.arg: None for k in call.keywords})
    except TypeError as e:
        return str(e)
    return None


def test_the_snippets_import_what_exists_and_call_it_with_arguments_it_takes() -> None:
    found = 0
    bad = []
    for page, code in _snippets():
        tree = ast.parse(code)  # a snippet that is not Python fails here, naming the page
        names = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                module = importlib.import_module(node.module)
                for alias in node.names:
                    if not hasattr(module, alias.name):
                        bad.append(f"{page}: {node.module} has no {alias.name}")
                    else:
                        names[alias.asname or alias.name] = getattr(module, alias.name)
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    importlib.import_module(alias.name)
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
                if node.func.id in names:
                    found += 1
                    why = _misfit(names[node.func.id], node)
                    if why:
                        bad.append(f"{page}: {ast.unparse(node)[:80]}: {why}")
    assert found > 10, found  # (the snippets were read)
    assert not bad, bad


def test_the_dotted_names_of_the_prose_resolve_and_their_arguments_fit() -> None:
    """`gatetrace.trace.evaluate.evaluate_policy(policy, env_config, 200)` and its kind: a call
    (values) binds; a signature (`f(kind, *, city, …)`, bare names) names only parameters."""
    found = 0
    bad = []
    for page in PAGES:
        for span in re.findall(r"`([^`\n]+)`", page.read_text("utf-8")):
            m = re.fullmatch(r"(gatetrace(?:\.\w+)+)(\(.*?\))?(?: -> .*)?", span.strip())
            if not m:
                continue
            found += 1
            try:
                obj = _resolve(m.group(1))
            except AttributeError as e:
                bad.append(f"{page.name}: {span}: {e}")
                continue
            if not m.group(2):
                continue
            args = re.sub(r",\s*(…|\.\.\.)", "", m.group(2)).replace("=…", "=None")
            call = ast.parse("f" + args.replace("*, ", ""), mode="eval").body
            why = _misfit(obj, call)
            if why:
                params = inspect.signature(obj).parameters
                named = [a.id for a in call.args if isinstance(a, ast.Name)]
                named += [k.arg for k in call.keywords]
                if len(named) < len(call.args) + len(call.keywords) or set(named) - set(params):
                    bad.append(f"{page.name}: {span}: {why}")
    assert found > 20, found
    assert not bad, bad


def _preset_rows(page: str) -> dict[str, tuple[str, str]]:
    """``field: (paper, cpu)`` of the preset tables of ``page`` (rows ``| `field` | paper |
    cpu | …``; a row of several fields gives one value each, ``same`` the paper's)."""
    rows: dict[str, tuple[str, str]] = {}
    text = (ROOT / "docs" / page).read_text("utf-8")
    row = r"^\| ((?:`\w+`(?:, )?)+) \| ([^|]+) \| ([^|]+) \|"
    for names, paper, cpu in re.findall(row, text, re.M):
        fields = re.findall(r"`(\w+)`", names)
        papers = [v.strip() for v in paper.split(",")]
        cpus = papers if cpu.strip() == "same" else [v.strip() for v in cpu.split(",")]
        assert len(papers) == len(cpus) == len(fields), names
        rows.update(zip(fields, zip(papers, cpus, strict=True), strict=True))
    return rows


def test_the_preset_tables_of_the_training_page_give_the_presets_values() -> None:
    import json

    from gatetrace.train.config import PPO_PRESETS
    from gatetrace.train.run import TRAIN_PRESETS

    rows = _preset_rows("training.md")
    assert {"buffer_size", "max_grad_norm", "total_steps", "checkpoint_interval"} <= set(rows)
    for field, shown in rows.items():
        for text, name in zip(shown, ("paper", "cpu"), strict=True):
            preset = {**TRAIN_PRESETS[name].to_dict(), **PPO_PRESETS[name].to_dict()}
            assert json.loads(text) == preset[field], f"{field} ({name}): {text}"


def _command_lines(text: str) -> list[str]:
    """The inline code spans and the lines of the plain and ``bash`` code blocks of a page
    (a line continued with a backslash joined to the next)."""
    blocks = re.findall(r"```(?:bash)?\n(.*?)```", text, re.S)
    lines = [line for b in blocks for line in b.replace("\\\n", " ").splitlines()]
    return re.findall(r"`([^`\n]+)`", text) + lines


def test_the_command_lines_of_the_docs_name_options_their_commands_have() -> None:
    """`gatetrace wind build --directions 8` and its kind: each option shown after a command
    is one of that command's, and each FIELD of `--env-set` / `--ppo-set` / `--policy-set
    FIELD=JSON` is a field of the config it sets."""
    import dataclasses

    import typer

    from gatetrace.cli import app
    from gatetrace.env.config import EnvConfig
    from gatetrace.policy.config import PolicyConfig
    from gatetrace.train.config import PPOConfig

    fields = {
        flag: {f.name for f in dataclasses.fields(cls)}
        for flag, cls in (("--env-set", EnvConfig), ("--ppo-set", PPOConfig),
                          ("--policy-set", PolicyConfig))
    }  # fmt: skip
    root = typer.main.get_command(app)
    found = 0
    bad = set()
    for page in PAGES:
        for span in _command_lines(page.read_text("utf-8")):
            for m in re.finditer(r"\bgatetrace ([a-z][a-z-]*(?: [a-z][a-z-]*)?)([^|;&#]*)", span):
                words, cmd, used = m.group(1).split(), root, []
                while words and hasattr(cmd, "commands") and words[0] in cmd.commands:
                    cmd = cmd.commands[words.pop(0)]
                    used.append(cmd.name)
                if not used or hasattr(cmd, "commands"):  # (prose: "gatetrace makes …")
                    continue
                rest = " ".join(words) + m.group(2)
                options = {o for p in cmd.params for o in (*p.opts, *p.secondary_opts)}
                for option in re.findall(r"(?<![\w-])(--?[a-zA-Z][\w-]*)", rest):
                    found += 1
                    if option not in options | {"--help"}:
                        bad.add(f"{page.name}: gatetrace {' '.join(used)} has no {option}")
                for flag, field in re.findall(r"(--(?:env|ppo|policy)-set) '?([a-z]\w*)=", rest):
                    if field not in fields[flag]:
                        bad.add(f"{page.name}: {flag} {field}: no such field")
    assert found > 100, found  # (the command lines were read)
    assert not bad, sorted(bad)


class _Parsed(Exception):
    """Raised in place of ``parse_args`` to hand back the parser a script built."""

    def __init__(self, parser) -> None:
        self.parser = parser


def _script_parser(path: Path):
    """The ``argparse`` parser that the script at ``path`` builds in its ``main``, caught at its
    ``parse_args`` (nothing of the script runs past it)."""
    import argparse
    import importlib.util
    import sys

    # (run as ``python FOLDER/X.py``, a script's folder is first on the path: the benchmarks
    # import their _args.py, a script its neighbour)
    sys.path.insert(0, str(path.parent))
    try:
        spec = importlib.util.spec_from_file_location(path.stem, path)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(path.parent))

    def caught(self, *args, **kwargs):
        raise _Parsed(self)

    real = argparse.ArgumentParser.parse_args
    argparse.ArgumentParser.parse_args = caught
    try:
        mod.main(*([[]] if inspect.signature(mod.main).parameters else []))
    except _Parsed as p:
        return p.parser
    finally:
        argparse.ArgumentParser.parse_args = real
    raise AssertionError(f"{path.name}: main() never parsed its arguments")


def _page_commands(text: str) -> list[str]:
    """The code of a page: each line of its code blocks (a line continued with a backslash
    joined to the next) and each inline code span, one that breaks across lines joined."""
    blocks = re.findall(r"```[a-z]*\n(.*?)```", text, re.S)
    prose = re.sub(r"```[a-z]*\n.*?```", "", text, flags=re.S)
    lines = [line for b in blocks for line in b.replace("\\\n", " ").splitlines()]
    return [" ".join(s.split()) for s in re.findall(r"`([^`]+)`", prose)] + lines


#: ``[NAME=VALUE …] python|bash benchmarks/X.py|scripts/X.sh ARGUMENTS`` up to the end of the
#: command (``;``, ``&&``, `` & ``, `` | ``, ``#``, ``>``).
_SCRIPT_COMMAND = re.compile(
    r"((?:\b[A-Z][A-Z0-9_]*=\S*\s+)*)\b(?:python|bash) ((?:benchmarks|scripts)/[\w.]+)"
    r"((?:(?!\s[|&#>]\s|;|&&).)*)"
)


def test_the_script_commands_of_the_docs_name_scripts_and_arguments_they_have(
    monkeypatch,
) -> None:
    """`python benchmarks/wind_lookup.py --threads 1 2 --steps 400` and its kind: the script
    exists and its own parser takes what the command gives (placeholders such as ``RUN`` or
    ``--threads T`` read as a path and 1, ``[--flag]`` as the flag, ``all|even`` as its first);
    each ``NAME=`` before ``bash scripts/X.sh`` is a variable the script reads."""
    import shlex

    import numba

    # (the docs' thread counts were measured on other machines; numba's pool here may be smaller)
    monkeypatch.setattr(numba.config, "NUMBA_NUM_THREADS", 1024)
    parsers: dict[str, object] = {}
    found = 0
    bad = []
    for page in PAGES:
        for code in _page_commands(page.read_text("utf-8")):
            for m in _SCRIPT_COMMAND.finditer(code):
                env, script, rest = m.groups()
                found += 1
                path = ROOT / script
                if not path.is_file():
                    bad.append(f"{page.name}: no {script}")
                    continue
                if path.suffix == ".sh":
                    text = path.read_text("utf-8")
                    for name in re.findall(r"([A-Z][A-Z0-9_]*)=", env):
                        if not re.search(rf"\$\{{?{name}\b", text):
                            bad.append(f"{page.name}: {script} reads no {name}")
                    continue
                if script not in parsers:
                    parsers[script] = _script_parser(path)
                rest = re.sub(r"[\[\]…]", " ", rest)
                rest = re.sub(r"\|[\w-]+", "", rest)  # (`all|even`: one of them)
                argv = [re.sub(r"^[A-Z]$", "1", a) for a in shlex.split(rest)]
                try:
                    parsers[script].parse_args(argv)
                except SystemExit:
                    bad.append(f"{page.name}: {script} {' '.join(argv)}")
    assert found > 50, found  # (the commands were read)
    assert not bad, bad


def test_every_command_and_option_of_the_help_is_in_the_docs() -> None:
    """Each `gatetrace` command that `--help` lists is shown in docs/ as `gatetrace CMD`, and
    each of its options is named there: the option itself, and of an on/off pair the side
    that changes the default (`--no-baseline` where `--baseline` is on by default; both where
    the default depends on other options, as a recipe's)."""
    import typer

    from gatetrace.cli import app

    text = "\n".join(p.read_text("utf-8") for p in sorted((ROOT / "docs").glob("*.md")))
    missing = []

    def named(option: str) -> bool:
        return re.search(rf"(?<![\w-]){re.escape(option)}(?![\w-])", text) is not None

    def walk(cmd, path: list[str]) -> None:
        if hasattr(cmd, "commands"):
            for name, sub in cmd.commands.items():
                if not sub.hidden:
                    walk(sub, [*path, name])
            return
        name = " ".join(path)
        if not re.search(rf"\bgatetrace {re.escape(name)}\b", text):
            missing.append(f"gatetrace {name}")
        for p in cmd.params:
            if getattr(p, "hidden", False) or not p.opts[0].startswith("-"):
                continue
            on, off = [o for o in p.opts if o != "--help"], list(p.secondary_opts)
            if not on:
                continue
            if not off:  # (an option with a value, or a flag alone)
                wanted = on[:1] if not any(named(o) for o in on) else []
            elif p.default is True:
                wanted = off
            elif p.default is False:
                wanted = on
            else:  # (None: the default is another option's)
                wanted = [*on, *off]
            missing.extend(f"gatetrace {name} {o}" for o in wanted if not named(o))

    walk(typer.main.get_command(app), [])
    assert not missing, missing


#: The packages whose ``__all__`` docs/api.md lists, in its order (its ``## `package` `` titles).
API_PACKAGES = (
    "gatetrace", "gatetrace.city", "gatetrace.wind", "gatetrace.env", "gatetrace.policy",
    "gatetrace.train", "gatetrace.trace", "gatetrace.analysis", "gatetrace.report",
    "gatetrace.explain", "gatetrace.pipeline",
)  # fmt: skip


def test_the_api_page_lists_every_public_name_and_only_those() -> None:
    # (before it, 45 of the 95 names of the packages' __all__ were named on no page)
    text = (ROOT / "docs" / "api.md").read_text("utf-8")
    sections = re.split(r"^## `([\w.]+)`\n", text, flags=re.M)
    listed = dict(zip(sections[1::2], sections[2::2], strict=True))
    assert tuple(listed) == API_PACKAGES
    for package, body in listed.items():
        rows = [line for line in body.splitlines() if line.startswith("| `")]
        names = {n for row in rows for n in re.findall(r"`(\w+)`", row.split(" | ")[0])}
        public = set(importlib.import_module(package).__all__)
        assert names == public, (package, sorted(public - names), sorted(names - public))


def _block(page: str, marker: str) -> str:
    """The one ```python block of docs/``page`` that holds ``marker``."""
    text = (ROOT / "docs" / page).read_text("utf-8")
    blocks = [b for b in re.findall(r"```python\n(.*?)```", text, re.S) if marker in b]
    assert len(blocks) == 1, (page, marker, len(blocks))
    return blocks[0]


def test_the_cheap_snippets_run_as_written(tmp_path: Path, monkeypatch) -> None:
    """The snippets that need no trained run or pipeline folder run as the page shows them: the
    policy's forward, the traces of one's own env written, and the reading of a trace file (one
    in the folder the snippet names, of synthetic traces)."""
    from gatetrace.trace import write_traces
    from gatetrace.trace.synthetic import synthetic_traces

    monkeypatch.chdir(tmp_path)
    write_traces(Path("traces", "unconstrained.parquet"), synthetic_traces(2, 30))
    for page, marker in (
        ("policy.md", "out: PolicyOutput = policy(obs, state, episode_start)"),
        ("traces.md", 'write_traces("reach.parquet", traces)'),
        ("traces.md", 'tr = read_traces("traces/unconstrained.parquet")'),
    ):
        exec(compile(_block(page, marker), f"docs/{page}", "exec"), {})
    assert Path("reach.parquet").is_file()
