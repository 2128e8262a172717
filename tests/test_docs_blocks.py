"""The code in the documentation runs: Python blocks execute, ``omm-pem`` command lines parse.

Conventions for ``docs/*.md`` (the README's Python blocks run in ``tests/test_readme.py``):

- A fenced ```` ```python ```` block is run, unless its first line is ``# not run: <reason>``
  (for code that needs a dataset the tests cannot have, such as the KIT recordings). The blocks
  of one page run in order, in one namespace, from a temporary working folder, so a page may
  build on its earlier blocks and write relative paths.
- Shell sessions are ```` ```bash ```` (commands only) or ```` ```console ```` (commands after
  ``$ ``, followed by their output); other fences (```` ```text ````, ```` ```yaml ````, bare)
  are not run.
- Every ``omm-pem ...`` (or ``python -m omm_pem`` / ``torchrun ... -m omm_pem``) command in a
  ``bash``, ``console`` or bare block, and in inline code, in the docs and the README, is parsed
  by the real parser: its subcommand and options must exist (and appear in that subcommand's
  ``--help``), its values must be of the right type, and its ``--preset`` and ``--set`` must make
  a valid config. Commands are not executed (some train for minutes). A command whose shown
  output is an ``error:`` line may fail its config, but then with the message shown. Inline code
  with a placeholder in capitals (``omm-pem COMMAND --help``) is skipped, and inline code that is
  only a subcommand's name (``omm-pem bench``) must name one that exists.
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from omm_pem import cli
from omm_pem.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted((ROOT / "docs").glob("*.md"))
FENCE = re.compile(r"^```([\w-]*)[^\n]*\n(.*?)^```", re.S | re.M)
NOT_RUN = re.compile(r"# not run: \S")


def python_blocks(page: Path) -> list[str]:
    return [code for lang, code in FENCE.findall(page.read_text(encoding="utf-8")) if lang == "python"]


def _commands_in_shell(line: str) -> list[str]:
    """The ``omm-pem`` invocations of one shell line, as argument strings after the program name."""
    found = []
    for part in re.split(r"&&|\|\||;|\|", line):
        part = part.strip()
        match = re.match(r"(?:omm-pem|python3? -m omm_pem|torchrun .*?-m omm_pem)(?:\s+(.*)|$)", part)
        if match:
            found.append(match.group(1) or "")
    return found


def commands(path: Path) -> list[tuple[str, str, str | None]]:
    """(where, arguments, shown error or None) of every ``omm-pem`` command on a page."""
    text = path.read_text(encoding="utf-8")
    found = []
    for lang, code in FENCE.findall(text):
        if lang not in ("bash", "console", "sh", "shell", ""):
            continue
        lines = code.splitlines()
        for i, line in enumerate(lines):
            if lang == "console":
                if not line.startswith("$ "):
                    continue
                line = line[2:]
            shown = lines[i + 1] if lang == "console" and i + 1 < len(lines) else ""
            error = shown if re.match(r"omm-pem [\w-]+: error: ", shown) else None
            found += [(f"{path.name}: {line}", args, error) for args in _commands_in_shell(line.split(" #")[0])]
    prose = FENCE.sub("", text)
    for span in (" ".join(s.split()) for s in re.findall(r"`(omm-pem [^`]*)`", prose)):
        if not re.search(r"\b[A-Z]{3,}\b", span):
            # `omm-pem run` in a sentence names the subcommand; only its existence is checked
            name = " (name)" if len(span.split()) == 2 and not span.split()[1].startswith("-") else ""
            found += [(f"{path.name}: `{span}`{name}", args, None) for args in _commands_in_shell(span)]
    return found


ALL_COMMANDS = [c for page in [*PAGES, ROOT / "README.md"] for c in commands(page)]
COMMAND_IDS = [f"{where.split(':')[0]}-{k}" for k, (where, _, _) in enumerate(ALL_COMMANDS)]


def _help(argv: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as exit_info:
        cli.main([*argv, "--help"])
    assert exit_info.value.code == 0
    return capsys.readouterr().out


def test_pages_have_code():
    assert sum(len(python_blocks(p)) for p in PAGES) >= 5
    assert len(ALL_COMMANDS) >= 20
    assert {shlex.split(args)[0] for _, args, _ in ALL_COMMANDS if args and not args.startswith("-")} >= {
        "synth", "train", "evaluate", "forecast", "visualize", "bench", "run"}  # fmt: skip


@pytest.mark.parametrize("page", [p for p in PAGES if python_blocks(p)], ids=lambda p: p.stem)
def test_python_blocks_run(page, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": "__docs__"}
    for k, code in enumerate(python_blocks(page)):
        first = code.lstrip().splitlines()[0] if code.strip() else ""
        if first.startswith("# not run"):
            assert NOT_RUN.match(first), f"{page.name} block {k}: '# not run:' needs a reason"
            compile(code, f"{page.name}[{k}]", "exec")  # it must still be valid Python
            continue
        exec(compile(code, f"{page.name}[{k}]", "exec"), namespace)


@pytest.mark.parametrize("where,args,error", ALL_COMMANDS, ids=COMMAND_IDS)
def test_command_parses(where, args, error, capsys):
    argv = shlex.split(args)
    if where.endswith(" (name)"):
        assert argv[0] in _help([], capsys), f"{where}: no such subcommand"
        return
    if "--help" in argv or "--version" in argv:
        with pytest.raises(SystemExit) as exit_info:
            cli.main(argv)
        assert exit_info.value.code == 0, where
        return
    with _no_exit(where):
        parsed = cli._merged(cli.build_parser().parse_args(argv))
    # every option is in the --help of the part of the command line it stands in
    helps = {"": _help([], capsys), parsed.command: _help([parsed.command], capsys)}
    scope = ""
    for token in argv:
        if token == parsed.command and scope == "":
            scope = parsed.command
        elif token.startswith("--"):
            assert token.split("=")[0] in helps[scope], f"{where}: {token} is not in the --help"
    parsed.config = None  # a config file of the docs' example need not exist here
    try:
        cli.resolve_config(parsed)
    except ConfigError as exc:
        assert error is not None, f"{where}: {exc}"
        assert " ".join(str(exc).split()) in error, f"{where}: shown {error!r}, got {exc}"


class _no_exit:
    """Turns argparse's exit into a test failure that names the command."""

    def __init__(self, where: str) -> None:
        self.where = where

    def __enter__(self):
        return self

    def __exit__(self, kind, value, traceback):
        if kind is SystemExit:
            pytest.fail(f"{self.where}: the parser refused it ({value})")
        return False


def test_console_script_runs():
    """The installed ``omm-pem`` program (not only ``python -m omm_pem``) starts."""
    script = Path(sys.executable).with_name("omm-pem")
    if not script.exists():
        pytest.skip(f"no omm-pem script beside {sys.executable}")
    done = subprocess.run([str(script), "run", "--help"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "--preset" in done.stdout


def test_adapters_page_shows_the_example_forecaster():
    """The forecaster that docs/adapters.md wraps is the one of examples/wrap_your_decoder.py, line for line."""

    def forecaster(text: str) -> str:
        return text.split("class TinyGRU", 1)[1].split("\n\n\n", 1)[0]

    page = (ROOT / "docs" / "adapters.md").read_text(encoding="utf-8")
    example = (ROOT / "examples" / "wrap_your_decoder.py").read_text(encoding="utf-8")
    assert forecaster(page) == forecaster(example)
