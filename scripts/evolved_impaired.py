"""Does evolving with impairments close the reality gap? Teams evolved noiseless (experiment E) and
teams evolved with impairments (its variant E-impaired) flown in both worlds on the same placements.

For each experiment E, the world keys in which E-impaired's runs differ from E's (read from their
config.toml; only impairment keys may differ) define the impaired world; the noiseless world sets
them to E's values. Both groups of runs are flown in each world by ``mav-gs transfer`` (its own
placements, the same for every run and both worlds, so a run's two figures differ only by the
world) into OUT/E-noiseless-world/ and OUT/E-impaired-world/. Then OUT/evolved-impaired.json (every
number) and OUT/EVOLVED-IMPAIRED.md (a generated 2 x 2 table per experiment, and each group's gap:
the per-run change from the noiseless to the impaired world, mean and 95 % t-interval over runs)
are written atomically from the transfer.json files.

    python scripts/evolved_impaired.py --out results/reality-gap/evolved-impaired
    python scripts/evolved_impaired.py --out results/reality-gap/evolved-impaired --render-only
    python scripts/evolved_impaired.py --out /tmp/ei --experiments prelim-downtown --episodes 200
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tomllib
from pathlib import Path

VARIANT_SUFFIX = "-impaired"
WORLDS = ("noiseless", "impaired")
JSON_NAME = "evolved-impaired.json"
MD_NAME = "EVOLVED-IMPAIRED.md"


def impairment_keys() -> set[str]:
    from evolve.study.reality_gap import IMPAIRMENTS

    return {i.key for i in IMPAIRMENTS} | {"gps_quantum_m"}


def world_of(run_group: Path) -> tuple[dict, Path]:
    """The [world] table of the first run below ``run_group`` (its config.toml)."""
    configs = sorted(run_group.glob("s*/config.toml"))
    if not configs:
        raise SystemExit(f"evolved_impaired: {run_group}: no run directory (s*/config.toml)")
    with configs[0].open("rb") as f:
        return tomllib.load(f).get("world", {}), configs[0]


def the_two_worlds(base: Path, variant: Path) -> tuple[dict, dict]:
    """(noiseless, impaired) world-key overrides: the keys where the variant differs from the base."""
    wb, cb = world_of(base)
    wv, cv = world_of(variant)
    allowed = impairment_keys()
    differ = sorted(k for k in set(wb) | set(wv) if wb.get(k) != wv.get(k))
    bad = [k for k in differ if k not in allowed]
    if bad:
        raise SystemExit(
            f"evolved_impaired: {cv} and {cb} differ in [world] {', '.join(bad)}: not impairment keys"
        )
    if not differ:
        raise SystemExit(f"evolved_impaired: {cv} sets no impairment that {cb} does not")
    from sitl.settings import WorldSettings

    default = WorldSettings()  # config.toml leaves a key at its default out
    base = {k: wb.get(k, getattr(default, k)) for k in differ}
    return base, {k: wv.get(k, getattr(default, k)) for k in differ}


def fly(results: Path, exp: str, world: str, overrides: dict, out: Path, episodes: int) -> None:
    words = [str(results / exp), str(results / (exp + VARIANT_SUFFIX)), "--maps"]
    words += [world_of(results / exp)[0]["map"], "--episodes", str(episodes), "--quiet"]
    for k, v in overrides.items():
        words += ["--set", f"{k}={v}"]
    words += ["--out", str(out / f"{exp}-{world}-world")]
    print(f"evolved_impaired: {exp}, {world} world", flush=True)
    subprocess.run([sys.executable, "-m", "ground_station.cli", "transfer", *words], check=True)


def summarize(out: Path, experiments: list[str]) -> dict:
    from evolve.study.stats import Estimate

    data: dict = {"format": "mavswarm-evolved-impaired", "version": 1, "experiments": {}}
    for exp in experiments:
        flown = {}
        for world in WORLDS:
            path = out / f"{exp}-{world}-world" / "transfer.json"
            if not path.exists():
                raise SystemExit(f"evolved_impaired: {path}: missing (fly it first, without --render-only)")
            flown[world] = json.loads(path.read_text())
        groups = {}
        for group in (exp, exp + VARIANT_SUFFIX):
            per_world = {}
            for world in WORLDS:
                runs = [r for r in flown[world]["runs"] if r["experiment"] == group]
                per_world[world] = {r["path"]: r["maps"][0] for r in runs}
            paths = sorted(per_world["noiseless"])
            if sorted(per_world["impaired"]) != paths:
                raise SystemExit(f"evolved_impaired: {exp}: the two worlds flew different runs of {group}")
            row = {"runs": paths}
            for world in WORLDS:
                pts = [per_world[world][p] for p in paths]
                est = Estimate.of([p["success_pct"] for p in pts])
                row[world] = {
                    "success_pct_mean": est.mean,
                    "success_pct_t95_half": est.half if est.n >= 2 else None,
                    "captured": sum(p["captured"] for p in pts),
                    "episodes": sum(p["episodes"] for p in pts),
                }
            gap = Estimate.of(
                [
                    per_world["impaired"][p]["success_pct"] - per_world["noiseless"][p]["success_pct"]
                    for p in paths
                ]
            )
            row["gap_pct_points"] = {"mean": gap.mean, "t95_half": gap.half if gap.n >= 2 else None}
            groups[group] = row
        data["experiments"][exp] = {
            "impaired_world": flown["impaired"]["world"],
            "noiseless_world": flown["noiseless"]["world"],
            "seed_base": flown["noiseless"]["seed_base"],
            "episodes_per_run": flown["noiseless"]["episodes_requested"],
            "groups": groups,
            "commands": {w: flown[w]["provenance"]["command"] for w in WORLDS},
        }
    return data


def _pm(mean: float, half: float | None) -> str:
    return f"{mean:.1f}" if half is None else f"{mean:.1f} ± {half:.1f}"


def render(data: dict) -> str:
    lines = [
        "# Evolved with impairments, or without: both flown in both worlds",
        "",
        f"Generated by `scripts/evolved_impaired.py` from {JSON_NAME} (every number is there) and the "
        "transfer.json files beside it; do not edit. Short-budget runs (`results/short/`), not the paper's budget.",
        "",
    ]
    for exp, e in data["experiments"].items():
        keys = ", ".join(f"`{k} = {v:g}`" for k, v in e["impaired_world"].items())
        lines += [
            f"## {exp}",
            "",
            f"Impaired world: {keys}; the noiseless world sets the same keys to {exp}'s own values. "
            f"Each run's team (best.npz) flies {e['episodes_per_run']} placements in each world, the same "
            "placements for every run and both worlds. Success % of the target captured: mean over runs "
            "± the half-width of its 95 % t-interval (none for one run); gap: the per-run change from the "
            "noiseless to the impaired world, in percentage points.",
            "",
            "| team evolved | runs | flown noiseless | flown impaired | gap (points) |",
            "|---|---:|---:|---:|---:|",
        ]
        for group, g in e["groups"].items():
            cells = [_pm(g[w]["success_pct_mean"], g[w]["success_pct_t95_half"]) for w in WORLDS]
            gap = _pm(g["gap_pct_points"]["mean"], g["gap_pct_points"]["t95_half"])
            how = "with impairments" if group.endswith(VARIANT_SUFFIX) else "noiseless"
            lines.append(f"| {how} (`{group}`) | {len(g['runs'])} | {cells[0]} | {cells[1]} | {gap} |")
        lines += ["", "Commands:", ""] + [f"- `{c}`" for c in e["commands"].values()] + [""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, type=Path, help="folder for the transfers and the table")
    p.add_argument("--results", type=Path, default=Path("results/short"), help="where E and E-impaired are")
    p.add_argument("--experiments", default="prelim-downtown,B-fixed", help="comma-separated (default: both)")
    p.add_argument("--episodes", type=int, default=1000, help="placements per run and world (default 1000)")
    p.add_argument("--render-only", action="store_true", help="fly nothing: rebuild the table from the JSON")
    args = p.parse_args(argv)
    from maps.files import atomic_write_json, atomic_write_text

    experiments = [e for e in args.experiments.split(",") if e]
    if not args.render_only:
        for exp in experiments:
            worlds = the_two_worlds(args.results / exp, args.results / (exp + VARIANT_SUFFIX))
            for world, overrides in zip(WORLDS, worlds, strict=True):
                fly(args.results, exp, world, overrides, args.out, args.episodes)
    data = summarize(args.out, experiments)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / JSON_NAME, data)
    atomic_write_text(args.out / MD_NAME, render(data))
    print(f"evolved_impaired: wrote {args.out / JSON_NAME}, {args.out / MD_NAME}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
