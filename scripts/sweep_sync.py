"""Carry a background sweep's runs from its git worktree into this checkout and commit them.

A paper-budget sweep runs from a separate worktree (so that code edits here never change what it
computes) and may outlive a session; a fresh machine restarts whatever was not committed. This
copies, for every run of the sweep's experiments:

  * a finished run's small files (config.toml, history.csv, best.npz, run.json, summary.json),
    once, when summary.json exists (the sweep writes it right after the run ends);
  * with --checkpoints, an unfinished run's config.toml, history.csv, run.json and its latest
    checkpoint only (older ones are removed here), so the next session resumes instead of
    restarting: ``mav-gs reproduce`` finds the checkpoint and the history prefix it names.

and commits each batch with ``git commit -- <paths>``, which leaves anything else staged alone.

    python scripts/sweep_sync.py --worktree /work/sweep-b --budget paper \\
        --experiments B-fixed,B-evader,C-unscaled,C-scaled [--checkpoints] [--every-s 300]

To resume on a fresh machine, copy the committed runs back into a new worktree (--restore) and
start the same ``mav-gs reproduce`` command there.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
from pathlib import Path

SMALL = ("config.toml", "history.csv", "best.npz", "run.json", "summary.json")
UNFINISHED = ("config.toml", "history.csv", "run.json")
HERE = Path(__file__).resolve().parent.parent


def _finished(run: Path) -> bool:
    import json

    try:
        return json.loads((run / "run.json").read_text()).get("status") == "finished"
    except (OSError, ValueError):
        return False


def _same(a: Path, b: Path) -> bool:
    return b.is_file() and a.read_bytes() == b.read_bytes()


def _runs(root: Path, budget: str, experiments: list[str]):
    for exp in experiments:
        d = root / "results" / budget / exp
        if d.is_dir():
            yield from sorted(
                (p for p in d.iterdir() if p.is_dir() and p.name[:1] == "s"), key=lambda p: p.name
            )


def sync_once(
    worktree: Path, checkout: Path, budget: str, experiments: list[str], checkpoints: bool
) -> list[str]:
    """Copy what changed; returns the repository paths written or removed."""
    changed: list[str] = []
    for run in _runs(worktree, budget, experiments):
        rel = run.relative_to(worktree)
        dest = checkout / rel
        if _finished(run):
            if not (run / "summary.json").is_file():
                continue  # the sweep writes it next; take the run when it is complete
            names = SMALL
            stale = dest / "checkpoints"
            if stale.is_dir():
                changed += [str(p.relative_to(checkout)) for p in stale.iterdir()]
                shutil.rmtree(stale)
        elif checkpoints:
            ckpts = sorted((run / "checkpoints").glob("gen-*.npz"))
            if not ckpts:
                continue
            names = (*UNFINISHED, f"checkpoints/{ckpts[-1].name}")
            old = dest / "checkpoints"
            if old.is_dir():
                for p in old.glob("gen-*.npz"):
                    if p.name != ckpts[-1].name:
                        p.unlink()
                        changed.append(str(p.relative_to(checkout)))
        else:
            continue
        for name in names:
            src, dst = run / name, dest / name
            if src.is_file() and not _same(src, dst):
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src, dst)
                changed.append(str(dst.relative_to(checkout)))
    return changed


def restore(worktree: Path, checkout: Path, budget: str, experiments: list[str]) -> None:
    """Copy the committed runs (finished and checkpointed) of the sweep into the worktree."""
    for run in _runs(checkout, budget, experiments):
        dest = worktree / run.relative_to(checkout)
        shutil.copytree(run, dest, dirs_exist_ok=True)


def commit(checkout: Path, paths: list[str], budget: str) -> None:
    if not paths:
        return
    runs = sorted({"/".join(Path(p).parts[2:4]) for p in paths})
    msg = f"results/{budget}: sweep files of {', '.join(runs)} (scripts/sweep_sync.py)"
    for attempt in range(20):  # another git command may hold the index lock for a moment
        add = subprocess.run(
            ["git", "-C", str(checkout), "add", "-A", "-f", "--", *paths], capture_output=True, text=True
        )
        if add.returncode == 0:
            done = subprocess.run(
                ["git", "-C", str(checkout), "commit", "-q", "-m", msg, "--", *paths],
                capture_output=True,
                text=True,
            )
            if done.returncode == 0:
                print(msg, flush=True)
                return
            err = done.stderr
        else:
            err = add.stderr
        if "index.lock" not in err:
            print(f"sweep_sync: git failed: {err.strip()}", file=sys.stderr, flush=True)
            return
        time.sleep(3 + attempt)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worktree", type=Path, required=True, help="the sweep's git worktree")
    ap.add_argument("--checkout", type=Path, default=HERE, help="where to commit (default: this checkout)")
    ap.add_argument("--budget", default="paper")
    ap.add_argument("--experiments", required=True, help="comma-separated experiment names")
    ap.add_argument(
        "--checkpoints", action="store_true", help="also carry unfinished runs' latest checkpoint"
    )
    ap.add_argument("--every-s", type=float, default=0.0, help="repeat every this many seconds (0: once)")
    ap.add_argument("--restore", action="store_true", help="copy committed runs into the worktree and exit")
    args = ap.parse_args(argv)
    exps = [e.strip() for e in args.experiments.split(",") if e.strip()]
    if args.restore:
        restore(args.worktree, args.checkout, args.budget, exps)
        return 0
    while True:
        commit(
            args.checkout,
            sync_once(args.worktree, args.checkout, args.budget, exps, args.checkpoints),
            args.budget,
        )
        if args.every_s <= 0:
            return 0
        time.sleep(args.every_s)


if __name__ == "__main__":
    sys.exit(main())
