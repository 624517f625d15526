"""``mav-gs``: the ground station's command line. Each sub-command lives in its own module with a
``register(subparsers)`` function; this file only wires them and turns expected errors
(``UserError`` and its subclasses) into one clear line on stderr and exit status 2."""

import argparse
import importlib
import sys

# Sub-command modules, in the order --help lists them.
_COMMAND_MODULES = (
    "ground_station.demo_cmd",
    "ground_station.map_cmd",
    "ground_station.genome_cmd",
    "ground_station.replay_cmd",
    "ground_station.evolve_cmd",
    "ground_station.fly_cmd",
    "ground_station.warm_cmd",
    "ground_station.reproduce_cmd",
)


class UserError(Exception):
    """An error in what the user gave us (a file, a flag, a value): printed without a traceback."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mav-gs",
        description="mavswarm ground station: maps, genomes, evolution, replays and swarm flights.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:  # a command still being built must not break the others
            if exc.name != name:
                raise
            continue
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("mav-gs: interrupted", file=sys.stderr)
        return 130
    except UserError as exc:
        print(f"mav-gs: error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # MapError, ConfigError, GenomeError subclass ValueError with clear text
        if getattr(exc, "user_facing", False):
            print(f"mav-gs: error: {exc}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    # Run through the imported module, not __main__, so that the command modules' imports of
    # UserError name the same class that main() catches.
    from ground_station.cli import main as _main

    sys.exit(_main())
