"""The report's opening: what it is built from, the budget beside the paper's, how to read the tables.

The paper's budget is read from the shipped experiment files; which code ran the sweep sessions
from ``sweeps.jsonl`` (written by ``evolve.study.sweep.log_sweep``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

from evolve.study.paper import paper_budget
from evolve.study.readings import LAST_GENERATIONS
from evolve.study.runs import RunRecord, finished
from evolve.study.sections.tables import TOO_FEW
from evolve.study.stats import CONFIDENCE_PCT
from evolve.study.templates import say


def _paper_budget_text() -> str:
    pops, by_gen, runs = paper_budget()
    gens = [f"{g:,} generations for {', '.join(names)}" for g, names in by_gen.items()]
    return say(
        "header.paper_budget",
        populations=" or ".join(map(str, pops)),
        generations="; ".join(gens),
        runs=" or ".join(map(str, runs)),
    )


def code_lines(root: Path) -> list[str]:
    """Which code ran the sweep sessions (from ``sweeps.jsonl``)."""
    path = root / "sweeps.jsonl"
    if not path.is_file():
        return []
    # Per commit: "" (clean), "code" (its code differed from the commit) or "files" (entries written
    # before sweep.CODE_PATHS existed, which counted every tracked file, the sweep's own results too).
    seen: dict[str, str] = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            e = json.loads(line)
        except ValueError:
            continue
        c = e.get("git_commit") or "unknown"
        mark = (e.get("changes_scope") or "files") if e.get("tracked_changes") else ""
        seen[c] = "code" if "code" in (seen.get(c), mark) else (seen.get(c) or mark)
    text = {"": "", "code": say("header.code_changed"), "files": say("header.code_files_differed")}
    parts = [f"`{c[:12]}`{text[d]}" for c, d in seen.items()]
    return [say("header.code", commits=", ".join(parts))] if parts else []


def header_lines(
    root: Path, budget: str, runs: Mapping[str, list[RunRecord]], fresh_episodes: int
) -> list[str]:
    """The title and the bullets above the tables."""
    ns = sorted({len(finished(recs)) for recs in runs.values()})
    tests = sorted({r.cfg.budget.tests for recs in runs.values() for r in recs})
    return [
        f"# Reproduction report — budget `{budget}`",
        "",
        say("header.generated", root=f"{root.parent.name}/{root.name}"),
        "",
        say("header.budget", budget=budget, paper_budget=_paper_budget_text()),
        say("header.runs", counts=", ".join(str(n) for n in ns) or "none", confidence=CONFIDENCE_PCT),
        say(
            "header.readings",
            last=LAST_GENERATIONS,
            tests=" or ".join(map(str, tests)) or "–",
            fresh_episodes=fresh_episodes,
        ),
        say("header.diff", confidence=CONFIDENCE_PCT, too_few=TOO_FEW),
        *code_lines(root),
        "",
    ]
