"""Run the swarm tests (``pytest -m swarm``) many times in a row, as CI may start them: a
non-interactive job with SIGINT ignored. A test that fails one run in twenty blocks every later
submission at random; this finds it before CI does. Never part of the suite.

    python bench/swarm_repeat.py [--times 20] [--tests tests/test_swarm_lifecycle.py ...] [--no-sigint-ignored]
    python bench/swarm_repeat.py --log bench/swarm-repeat.jsonl --until-clean 20

Prints one line per round (passed, failed, seconds) and, at the end, every test that failed in
any round with the rounds it failed in; exit status 1 if any did. Each round is a separate pytest
process; its JUnit XML goes to a temporary folder.

With ``--log FILE`` each round is also appended to FILE as one JSON line: the commit, a digest of
the code under test (the tracked files of the packages, tests/ and pyproject.toml; the run is
refused while any of them has uncommitted changes, which the digest would not show), whether
SIGINT was ignored, the tests, what passed and failed, the wall time and the CPU. Rounds of the
same code therefore add up across sittings and machines: ``--until-clean N`` runs rounds until the
log ends in N clean rounds of this code (a failed round starts the count again), so a session too
short for all N can leave the rest to the next one as long as the code is unchanged.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from collections import defaultdict
from datetime import UTC, datetime
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LOG_FORMAT = "mavswarm-swarm-repeat"
# What the swarm tests run: a change to any tracked file here makes the rounds another code's.
CODE_PATHS = ("sitl", "autopilot", "evolve", "maps", "ground_station", "tests", "pyproject.toml")


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _git(*words: str) -> str:
    return subprocess.run(["git", *words], cwd=REPO, check=True, capture_output=True, text=True).stdout


def code_identity() -> tuple[str, str]:
    """(commit, digest of CODE_PATHS' tracked blobs). SystemExit if any of them is uncommitted."""
    dirty = _git("status", "--porcelain", "--untracked-files=no", "--", *CODE_PATHS).strip()
    if dirty:
        first = dirty.splitlines()[0]
        raise SystemExit(f"swarm_repeat: --log needs committed code; uncommitted: {first.strip()} ...")
    blobs = _git("ls-files", "-s", "--", *CODE_PATHS)
    return _git("rev-parse", "HEAD").strip(), hashlib.sha256(blobs.encode()).hexdigest()


def cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown CPU"


def read_log(path: Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            raise SystemExit(f"swarm_repeat: {path}:{n}: not JSON ({exc.msg})") from None
        if rec.get("format") != LOG_FORMAT:
            raise SystemExit(f"swarm_repeat: {path}:{n}: not a {LOG_FORMAT} record")
        out.append(rec)
    return out


def clean_streak(records: list[dict], digest: str, sigint_ignored: bool, tests: list[str]) -> int:
    """How many clean rounds of this code, SIGINT mode and test selection end the log in a row."""
    streak = 0
    for rec in records:
        if (rec["code_digest"], rec["sigint_ignored"], rec["tests"]) != (digest, sigint_ignored, tests):
            continue
        streak = streak + 1 if not rec["failed"] and rec["passed"] > 0 else 0
    return streak


def append_record(path: Path, rec: dict) -> None:
    """One JSON line, written in one call and synced: a kill leaves whole lines only."""
    line = (json.dumps(rec, sort_keys=True) + "\n").encode()
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line)
        os.fsync(fd)
    finally:
        os.close(fd)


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
    if not xml.exists():  # pytest died before writing its report: the round failed as a whole
        return 0, ["pytest (no JUnit report)"], time.perf_counter() - t0
    for case in ET.parse(xml).getroot().iter("testcase"):
        name = f"{case.get('classname')}::{case.get('name')}"
        if case.find("failure") is not None or case.find("error") is not None:
            failed.append(name)
        elif case.find("skipped") is None:
            passed += 1
    return passed, failed, time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--times", type=int, default=20, help="rounds to run (without --until-clean)")
    ap.add_argument("--tests", nargs="*", default=["tests"], help="test files or folders (default: tests)")
    ap.add_argument(
        "--no-sigint-ignored", action="store_true", help="start pytest with SIGINT at its default"
    )
    ap.add_argument("--log", type=Path, help="append each round to this JSON-lines file (see above)")
    ap.add_argument(
        "--until-clean",
        type=int,
        metavar="N",
        help="with --log: run until the log ends in N clean rounds of this code (at most --times more rounds "
        "when --times is given, else 3 N)",
    )
    args = ap.parse_args()
    sigint_ignored = not args.no_sigint_ignored
    commit = digest = ""
    streak = 0
    if args.until_clean is not None and args.log is None:
        ap.error("--until-clean needs --log")
    if args.log is not None:
        commit, digest = code_identity()
        streak = clean_streak(read_log(args.log), digest, sigint_ignored, args.tests)
    rounds = args.times
    if args.until_clean is not None:
        given = any(a == "--times" or a.startswith("--times=") for a in sys.argv[1:])
        rounds = args.times if given else 3 * args.until_clean
        print(
            f"swarm_repeat: the log ends in {streak} clean round(s) of code {digest[:12]} (commit {commit[:12]})"
        )
    failures: dict[str, list[int]] = defaultdict(list)
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(1, rounds + 1):
            if args.until_clean is not None and streak >= args.until_clean:
                break
            started = datetime.now(UTC).isoformat(timespec="seconds")
            load = os.getloadavg()[0]
            passed, failed, wall = one_round(args.tests, Path(tmp) / f"round{r}.xml", sigint_ignored)
            for name in failed:
                failures[name].append(r)
            streak = streak + 1 if not failed and passed > 0 else 0
            if args.log is not None:
                append_record(
                    args.log,
                    {
                        "format": LOG_FORMAT,
                        "version": 1,
                        "started_utc": started,
                        "commit": commit,
                        "code_digest": digest,
                        "sigint_ignored": sigint_ignored,
                        "tests": args.tests,
                        "passed": passed,
                        "failed": failed,
                        "wall_s": round(wall, 1),
                        "load_average_before": round(load, 2),
                        "cpu": cpu_name(),
                        "cpus": os.cpu_count(),
                    },
                )
            tail = f", {streak} clean in a row" if args.log is not None else ""
            print(
                f"round {r}/{rounds}: {passed} passed, {len(failed)} failed, {wall:.0f} s{tail}", flush=True
            )
    for name, failed_rounds in sorted(failures.items()):
        print(f"FAILED {name} in rounds {failed_rounds}")
    print(f"swarm_repeat: {len(failures)} test(s) failed at least once")
    if args.until_clean is not None:
        print(f"swarm_repeat: {streak} of {args.until_clean} clean rounds in a row of code {digest[:12]}")
        return 0 if streak >= args.until_clean and not failures else 1
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
