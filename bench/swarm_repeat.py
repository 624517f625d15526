"""Run the swarm tests (``pytest -m swarm``) many times in a row, as CI may start them: a
non-interactive job with SIGINT ignored. A test that fails one run in twenty blocks every later
submission at random; this finds it before CI does. Never part of the suite.

    python bench/swarm_repeat.py [--times 20] [--tests tests/test_swarm_lifecycle.py ...] [--no-sigint-ignored]

Prints one line per round (passed, failed, seconds) and, at the end, every test that failed in
any round with the rounds it failed in; exit status 1 if any did. Each round is a separate pytest
process; its JUnit XML goes to a temporary folder.
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def one_round(tests: list[str], xml: Path, sigint_ignored: bool) -> tuple[int, list[str], float]:
    t0 = time.perf_counter()
    cmd = [
        sys.executable,
        "-m",
        "pytest",
        "-q",
        "-m",
        "swarm",
        "-p",
        "no:cacheprovider",
        f"--junitxml={xml}",
        *tests,
    ]
    subprocess.run(
        cmd,
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        preexec_fn=_ignore_sigint if sigint_ignored else None,
        start_new_session=True,
    )
    passed, failed = 0, []
    for case in ET.parse(xml).getroot().iter("testcase"):
        name = f"{case.get('classname')}::{case.get('name')}"
        if case.find("failure") is not None or case.find("error") is not None:
            failed.append(name)
        elif case.find("skipped") is None:
            passed += 1
    return passed, failed, time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--times", type=int, default=20)
    ap.add_argument("--tests", nargs="*", default=["tests"], help="test files or folders (default: tests)")
    ap.add_argument(
        "--no-sigint-ignored", action="store_true", help="start pytest with SIGINT at its default"
    )
    args = ap.parse_args()
    failures: dict[str, list[int]] = defaultdict(list)
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(1, args.times + 1):
            passed, failed, wall = one_round(
                args.tests, Path(tmp) / f"round{r}.xml", not args.no_sigint_ignored
            )
            for name in failed:
                failures[name].append(r)
            print(f"round {r}/{args.times}: {passed} passed, {len(failed)} failed, {wall:.0f} s", flush=True)
    for name, rounds in sorted(failures.items()):
        print(f"FAILED {name} in rounds {rounds}")
    print(f"swarm_repeat: {args.times} rounds, {len(failures)} test(s) failed at least once")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
