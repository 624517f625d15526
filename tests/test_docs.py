"""The README and docs/ are a front door that must stay true: the README's length, links that
resolve inside the repository (none outside it), every docs page reachable from the README, every
documented ``mav-gs`` / ``mav-swarm`` command a real sub-command whose flags its parser accepts,
and every documented socket address on 127.0.0.1. The parsers are built in-process
(``ground_station.cli.build_parser``, ``sitl.swarm.build_parser``); nothing is run."""

from __future__ import annotations

import argparse
import contextlib
import io
import ipaddress
import re
import shlex
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DOCS = sorted((REPO / "docs").glob("*.md"))
PAGES = [README, *DOCS]

README_LINES = (150, 200)
LINK_RE = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FENCE_RE = re.compile(r"^```(\w*)\s*$")
# A documented command: the console script, or the module it runs.
COMMAND_RE = re.compile(
    r"(?<![\w/.-])(?P<prog>mav-gs|mav-swarm|python3? -m ground_station\.cli|python3? -m sitl\.swarm)"
    r"\s+(?P<sub>[a-z][\w-]*)"
)
FLAG_RE = re.compile(r"(?<![\w-])(--[a-z][a-z0-9-]*)")
SHELL_END_RE = re.compile(r"\s(?:&&|\|\||;|&|\|)(?:\s|$)|\)\s*$")
IPV4_RE = re.compile(r"(?<![\d.])(\d{1,3}(?:\.\d{1,3}){3})(?![\d.])")
HOST_RE = re.compile(r"(?:tcp/|udp/|udpin:|udpout:|tcp:|--bind[ =])\s*([A-Za-z0-9_.-]+)")


def _rel(path: Path) -> str:
    return str(path.relative_to(REPO))


def _code_blocks(path: Path) -> list[tuple[str, int, str]]:
    """(language, line number, line) of every line inside a fenced code block."""
    out, lang = [], None
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        m = FENCE_RE.match(line.strip())
        if m:
            lang = m.group(1) if lang is None else None
            continue
        if lang is not None:
            out.append((lang, n, line))
    return out


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    lines = [line for _, _, line in _code_blocks(path)]
    text = path.read_text(encoding="utf-8").splitlines()
    return {_slug(line.lstrip("#")) for line in text if line.startswith("#") and line not in lines}


def test_readme_is_a_front_door_of_150_to_200_lines():
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert README_LINES[0] <= n <= README_LINES[1], (
        f"README.md has {n} lines, not {README_LINES[0]}-{README_LINES[1]}"
    )


@pytest.mark.parametrize("page", PAGES, ids=_rel)
def test_every_relative_link_resolves_inside_the_repository(page: Path):
    bad = []
    for target in LINK_RE.findall(page.read_text(encoding="utf-8")):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # a scheme: http, https, mailto, file, ...
            bad.append(f"{target}: not a relative link")
            continue
        file_part, _, anchor = target.partition("#")
        dest = (page.parent / file_part).resolve() if file_part else page
        if not dest.is_relative_to(REPO):
            bad.append(f"{target}: outside the repository")
        elif not dest.is_file():
            bad.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            bad.append(f"{target}: no heading #{anchor} in {_rel(dest)}")
    assert not bad, f"{_rel(page)}: " + "; ".join(bad)


@pytest.mark.parametrize("page", PAGES, ids=_rel)
def test_no_link_or_path_points_outside_the_repository(page: Path):
    text = page.read_text(encoding="utf-8")
    bad = [m.group(0) for m in re.finditer(r"https?://\S*", text)]
    bad += [
        m.group(0)
        for m in re.finditer(r"(?<![\w.])/work/\S*|\S*\bshared/(?:paper-spec|DESIGN|STYLE|ISSUE)\S*", text)
    ]
    # ../ paths must stay inside the repository
    for m in re.finditer(r"(?<![\w./-])((?:\.\./)+[\w./-]*)", text):
        if not (page.parent / m.group(1)).resolve().is_relative_to(REPO):
            bad.append(m.group(1))
    assert not bad, f"{_rel(page)} points outside the repository: {sorted(set(bad))}"


def test_every_docs_page_is_linked_from_the_readme():
    linked = {
        (README.parent / t.partition("#")[0]).resolve() for t in LINK_RE.findall(README.read_text("utf-8"))
    }
    missing = [_rel(p) for p in DOCS if p.resolve() not in linked]
    assert not missing, f"docs pages the README does not link: {missing}"


@pytest.fixture(scope="module")
def parsers() -> dict[str, argparse.ArgumentParser]:
    from ground_station.cli import build_parser as gs_parser
    from sitl.swarm import build_parser as swarm_parser

    gs, swarm = gs_parser(), swarm_parser()
    return {
        "mav-gs": gs,
        "python -m ground_station.cli": gs,
        "python3 -m ground_station.cli": gs,
        "mav-swarm": swarm,
        "python -m sitl.swarm": swarm,
        "python3 -m sitl.swarm": swarm,
    }


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _options(parser: argparse.ArgumentParser) -> set[str]:
    return {s for action in parser._actions for s in action.option_strings}


def _documented_commands():
    """(page, line number, language, prog, segment) for every command named in a code block; a
    line naming two commands is split between them."""
    for page in PAGES:
        for lang, n, line in _code_blocks(page):
            found = list(COMMAND_RE.finditer(line))
            for i, m in enumerate(found):
                end = found[i + 1].start() if i + 1 < len(found) else len(line)
                yield page, n, lang, m.group("prog"), line[m.start() : end]


def test_the_docs_name_commands_at_all():
    progs = {prog for page, _, _, prog, _ in _documented_commands() if page == README}
    assert {"mav-gs", "mav-swarm"} <= progs


def _actions_required(parser: argparse.ArgumentParser) -> bool:
    return any(a.required for a in parser._actions if isinstance(a, argparse._SubParsersAction))


def _resolve(parsers, prog: str, words: list[str]) -> tuple[argparse.ArgumentParser | None, str]:
    """The parser of ``prog words...`` (sub-command, then its action if it has actions)."""
    parser, path = parsers[prog], prog
    for word in words[:2]:
        subs = _subparsers(parser)
        if not subs:
            break
        if word not in subs:
            if not _actions_required(parser) and word.startswith(("-", "#")):
                break  # a command whose actions are optional (``mav-gs experiments --paths``)
            return None, f"{path} has no sub-command {word!r} (it has {', '.join(subs)})"
        parser, path = subs[word], f"{path} {word}"
    return parser, path


def test_documented_commands_are_real_and_their_flags_are_accepted(parsers):
    bad = []
    for page, n, lang, prog, segment in _documented_commands():
        words = segment[len(prog) :].split()
        parser, path = _resolve(parsers, prog, words)
        where = f"{_rel(page)}:{n}"
        if parser is None:
            bad.append(f"{where}: {path}")
            continue
        known = _options(parser)
        for flag in FLAG_RE.findall(segment):
            if flag not in known:
                bad.append(f"{where}: {path} has no flag {flag}")
        if lang in ("bash", "sh", "console"):  # a command to copy: it must parse as written
            command = SHELL_END_RE.split(segment.split("  #")[0].split(" # ")[0])[0].strip()
            argv = shlex.split(command)[len(prog.split()) :]
            err = io.StringIO()
            try:
                with contextlib.redirect_stderr(err):
                    parsers[prog].parse_args(argv)
            except SystemExit:
                bad.append(f"{where}: `{command}` does not parse: {err.getvalue().strip().splitlines()[-1]}")
    assert not bad, "\n".join(bad)


def _private(addr: str) -> bool:
    try:
        return ipaddress.IPv4Address(addr).is_private
    except ValueError:
        return False


def test_every_documented_socket_address_is_loopback():
    """Every address is 127.0.0.1, but for a private one on a line that says it is a placeholder
    (the hosts file of docs/swarm.md, which the user replaces with the machines' own)."""
    bad = []
    for page in PAGES:
        for n, line in enumerate(page.read_text(encoding="utf-8").splitlines(), 1):
            for addr in IPV4_RE.findall(line) + HOST_RE.findall(line):
                if addr not in ("127.0.0.1", "HOST", "PORT") and not addr.startswith("127.0.0.1"):
                    if "placeholder" in line and _private(addr):  # a hosts file's example address
                        continue
                    bad.append(f"{_rel(page)}:{n}: {addr}")
    assert not bad, "addresses other than 127.0.0.1: " + "; ".join(bad)
