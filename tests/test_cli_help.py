"""Every command line's --help, built in-process and walked sub-parser by sub-parser: every option
has help text, every command and action a description and examples, every example's flags are
accepted by the parser it illustrates, and the four console commands print the package's version
(``sitl.cli_help``)."""

from __future__ import annotations

import argparse
import re
import shlex
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from sitl.cli_help import package_version

ROOT = Path(__file__).resolve().parents[1]


def _gs() -> argparse.ArgumentParser:
    from ground_station.cli import build_parser

    return build_parser()


def _swarm() -> argparse.ArgumentParser:
    from sitl.swarm import build_parser

    return build_parser()


def _sitl() -> argparse.ArgumentParser:
    from sitl.vehicle_cli import build_parser

    return build_parser()


def _autopilot() -> argparse.ArgumentParser:
    from autopilot.main import build_parser

    return build_parser()


def _arbiter() -> argparse.ArgumentParser:
    from sitl.arbiter import build_parser

    return build_parser()


# (how a user runs it, the parser); the target process runs as a module, not a console script.
PROGRAMS: dict[str, tuple[str, Callable[[], argparse.ArgumentParser]]] = {
    "mav-gs": ("mav-gs", _gs),
    "mav-swarm": ("mav-swarm", _swarm),
    "mav-sitl": ("mav-sitl", _sitl),
    "mav-autopilot": ("mav-autopilot", _autopilot),
    "arbiter": ("python -m sitl.arbiter", _arbiter),
}
CONSOLE_COMMANDS = ("mav-gs", "mav-swarm", "mav-sitl", "mav-autopilot")
NO_HELP_NEEDED = {"-h", "--help", "--version"}


def walk(
    parser: argparse.ArgumentParser, words: tuple[str, ...] = ()
) -> Iterator[tuple[tuple[str, ...], argparse.ArgumentParser]]:
    """(the sub-command words below the program, parser) of ``parser`` and every sub-parser below it."""
    yield words, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from walk(sub, (*words, name))


def all_parsers() -> Iterator[tuple[str, str, tuple[str, ...], argparse.ArgumentParser]]:
    for key, (invocation, make) in PROGRAMS.items():
        for words, parser in walk(make()):
            yield key, invocation, words, parser


def example_lines(parser: argparse.ArgumentParser) -> list[str]:
    """The epilog's lines under 'examples:' (indented), comments dropped."""
    lines = (parser.epilog or "").splitlines()
    if "examples:" not in lines:
        return []
    out = []
    for line in lines[lines.index("examples:") + 1 :]:
        if not line.startswith("  "):
            break
        out.append(line.strip())
    return out


def test_the_walk_sees_every_command() -> None:
    seen = {" ".join((key, *words)) for key, _, words, _ in all_parsers()}
    for name in (
        "mav-gs experiments",
        "mav-gs evolve",
        "mav-gs replay",
        "mav-gs genome random",
        "mav-gs genome show",
        "mav-gs map check",
        "mav-gs map show",
        "mav-gs map list",
        "mav-gs fly",
        "mav-gs view",
        "mav-gs keygen",
        "mav-gs warm-cache",
        "mav-gs reproduce",
        "mav-gs demo",
        "mav-swarm up",
        "mav-swarm warm",
        "mav-swarm host",
        "mav-sitl",
        "mav-autopilot",
        "arbiter",
    ):
        assert name in seen, name


def test_every_option_has_help() -> None:
    missing = []
    for key, _, words, parser in all_parsers():
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                unhelped = [a.dest for a in action._choices_actions if not (a.help or "").strip()]
                missing += [f"{' '.join((key, *words))} {name} (in the command list)" for name in unhelped]
                continue
            if set(action.option_strings) & NO_HELP_NEEDED or action.help == argparse.SUPPRESS:
                continue
            if not (action.help or "").strip():
                missing.append(f"{' '.join((key, *words))} {'/'.join(action.option_strings) or action.dest}")
    assert not missing, "options without help: " + ", ".join(missing)


def test_every_command_has_a_description_and_examples() -> None:
    bad = []
    for key, invocation, words, parser in all_parsers():
        name = " ".join((key, *words))
        if not (parser.description or "").strip():
            bad.append(f"{name}: no description")
        if not isinstance(parser.formatter_class, type) or not issubclass(
            parser.formatter_class, argparse.RawDescriptionHelpFormatter
        ):
            bad.append(f"{name}: examples would be reflowed (not RawDescriptionHelpFormatter)")
        lines = example_lines(parser)
        command = " ".join((invocation, *words))
        if not lines:
            bad.append(f"{name}: no examples in the epilog")
        bad += [
            f"{name}: example {line!r} does not start with {command!r}"
            for line in lines
            if not (line + " ").startswith(command + " ")
        ]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("key", list(PROGRAMS))
def test_every_example_parses(key: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Each example line is accepted by the program's parser (which checks no file's existence)."""
    invocation, make = PROGRAMS[key]
    monkeypatch.chdir(tmp_path)
    n = 0
    for _words, parser in walk(make()):
        for line in example_lines(parser):
            argv = shlex.split(line, comments=True)[len(invocation.split()) :]
            try:
                make().parse_args(argv)
            except SystemExit as exc:
                pytest.fail(f"{line!r}: refused by its parser (exit {exc.code})")
            n += 1
    assert n >= 1


def test_examples_name_only_loopback_addresses() -> None:
    for key, _, words, parser in all_parsers():
        for line in example_lines(parser):
            for addr in re.findall(r"\b\d{1,3}(?:\.\d{1,3}){3}\b", line):
                assert addr == "127.0.0.1", f"{key} {' '.join(words)}: {line!r}"


@pytest.mark.parametrize("command", CONSOLE_COMMANDS)
def test_version(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    _, make = PROGRAMS[command]
    with pytest.raises(SystemExit) as exc:
        make().parse_args(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"{command} {package_version()}"


def test_the_version_is_the_projects() -> None:
    """The installed package is this checkout's (or none is installed and pyproject is read)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert package_version() == project["version"]
    assert set(CONSOLE_COMMANDS) == set(project["scripts"])
