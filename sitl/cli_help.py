"""What every command-line program of the project puts in its ``--help``: a description, an
epilog of example lines (``examples(...)``, shown as written with ``FORMATTER``) and, on the four
console commands, ``--version`` (``add_version``: the installed package's version). Standard
library only: the programs build their parsers before their heavy imports.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import tomllib
from pathlib import Path

DISTRIBUTION = "mavswarm"
FORMATTER = argparse.RawDescriptionHelpFormatter  # descriptions and examples keep their lines


def package_version() -> str:
    """The installed mavswarm's version; pyproject.toml's when the package is not installed (run
    from a checkout)."""
    try:
        return importlib.metadata.version(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:
        pyproject = Path(__file__).resolve().parents[1] / "pyproject.toml"
        return str(tomllib.loads(pyproject.read_text(encoding="utf-8"))["project"]["version"])


def add_version(parser: argparse.ArgumentParser) -> None:
    """``--version``: print 'PROG VERSION' and exit 0."""
    parser.add_argument(
        "--version",
        action="version",
        version=f"%(prog)s {package_version()}",
        help="print the program's version and exit",
    )


def examples(*lines: str) -> str:
    """An epilog of example command lines, one per line (everything on 127.0.0.1)."""
    return "examples:\n" + "\n".join(f"  {line}" for line in lines)
