"""The report's last sections: links to the plots, and the best team of each experiment, flown.

The flights' outcome.json files are written beside their flight.rrd by ``mav-gs reproduce``
(``ground_station.reproduce_cmd.write_flights``); the table reads them back.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

from evolve.study.sections.titles import FLIGHTS_TITLE, PLOTS_TITLE
from evolve.study.templates import say


def plots_lines(root: Path, plots: Sequence[Path]) -> list[str]:
    if not plots:
        return []
    lines = [f"## {PLOTS_TITLE}", ""]
    for p in plots:
        rel = p.relative_to(root).as_posix()
        lines.append(f"- [`{rel}`]({rel})")
    return lines + ["", say("artifacts.rrd"), ""]


def flights_lines(root: Path, flights: Mapping[str, Path] | None) -> list[str]:
    if not flights:
        return []
    lines = [
        f"## {FLIGHTS_TITLE}",
        "",
        say("artifacts.flights"),
        "",
        "| experiment | run | recording | outcome |",
        "|---|---|---|---|",
    ]
    for exp, path in flights.items():
        rel = path.relative_to(root).as_posix()
        oc = path.parent / "outcome.json"
        state, run = "–", "?"
        if oc.is_file():
            o = json.loads(oc.read_text())
            state = f"target {o['target']['state']}, {o['steps']} steps"
            run = f"s{o.get('run_seed', '?')}"
        lines.append(f"| {exp} | {run} | `{rel}` | {state} |")
    return lines + [""]
