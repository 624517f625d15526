"""``mav-gs experiments``: the shipped experiments, where their TOML files are, and one resolved.

    mav-gs experiments                  the paper's experiments, then the variants, the other
                                        optimizers and the ones beyond the paper, one line each
    mav-gs experiments --paths          the same with the file each one is read from
    mav-gs experiments show NAME        the experiment as a run would use it: every key written,
                                        defaults included (NAME may be a .toml file; --set applies)

Copy a shipped file (``--paths`` says where), edit it and pass it to ``mav-gs evolve --experiment
FILE.toml``; or change a key or two with ``--set KEY=VALUE`` (the same keys and checks).
"""

from __future__ import annotations

import argparse

from evolve.config import (
    experiment_paths,
    list_beyond_experiments,
    list_experiments,
    list_optimizer_experiments,
    list_variants,
    load_experiment,
    to_toml,
    with_overrides,
)
from sitl.cli_help import FORMATTER, examples

SET_HELP = (
    "change one key of the experiment, as in its file (repeatable): e.g. --set controller=elman, "
    "--set world.map=plain, --set generations=500; a relative map path is relative to the working directory"
)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``experiments`` (and its ``show`` action) to the ``mav-gs`` parser."""
    e = subparsers.add_parser(
        "experiments",
        help="list the shipped experiments, where their files are, or show one resolved",
        description=__doc__,
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-gs experiments           # then: mav-gs evolve --experiment NAME",
            "mav-gs experiments --paths   # where each shipped TOML file is (copy one to edit it)",
            "mav-gs experiments show A3 --set generations=500",
        ),
    )
    e.add_argument(
        "--paths",
        action="store_true",
        help="print the TOML file each experiment is read from, beside its name",
    )
    e.set_defaults(func=cmd_experiments)
    actions = e.add_subparsers(dest="experiments_command", metavar="ACTION")
    s = actions.add_parser(
        "show",
        help="print an experiment resolved: every key, defaults included",
        description="Print the experiment NAME (a shipped name or a .toml file) as a run would use it: "
        "every key\nwritten with its value, defaults included, after any --set. The output is itself "
        "an experiment file.",
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-gs experiments show A3",
            "mav-gs experiments show prelim-plain --set controller=elman --set generations=50",
            "mav-gs experiments show my_experiment.toml   # its absent keys filled in",
        ),
    )
    s.add_argument("name", metavar="NAME|FILE.toml", help="a shipped experiment or an experiment TOML file")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides", help=SET_HELP)
    s.set_defaults(func=cmd_show)


def cmd_experiments(args: argparse.Namespace) -> int:
    entries, variants, optimizers = list_experiments(), list_variants(), list_optimizer_experiments()
    beyond = list_beyond_experiments()
    paths = dict(experiment_paths()) if args.paths else {}
    width = max(len(name) for name, _ in entries + variants + optimizers + beyond)

    def show(group: list[tuple[str, str]]) -> None:
        for name, description in group:
            print(f"{name:<{width}}  {paths[name]}" if args.paths else f"{name:<{width}}  {description}")

    show(entries)
    if variants:
        print("\nVariants (evolve/experiments/variants/; not part of `--experiments all`):")
        show(variants)
    if optimizers:
        print(
            "\nOther optimizers (evolve/experiments/optimizers/; docs/optimizers.md; not part of `--experiments all`):"
        )
        show(optimizers)
    if beyond:
        print(
            "\nBeyond the paper (evolve/experiments/beyond/; docs/beyond.md; not part of `--experiments all`):"
        )
        show(beyond)
    return 0


def parse_overrides(items: list[str]) -> dict:
    """``KEY=VALUE`` strings as config overrides; VALUE is read as a TOML value (``40``, ``0.5``,
    ``true``, ``"text"``) and, if it is not one, taken as a bare string (``elman``)."""
    import tomllib

    from ground_station.errors import UserError

    out = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise UserError(f"--set {item!r}: expected KEY=VALUE (e.g. --set controller=elman)")
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw.strip()
        out[key.strip()] = value
    return out


def cmd_show(args: argparse.Namespace) -> int:
    cfg = with_overrides(load_experiment(args.name), **parse_overrides(args.overrides))
    print(to_toml(cfg, every_key=True), end="")
    return 0
