"""``mav-gs view``: open recordings (.rrd) in the rerun viewer, serving on loopback only.

    mav-gs view FILE [FILE ...] [--port PORT] [--print-command]

Opened on a file, rerun's viewer starts its gRPC server (which SDKs and other viewers connect to)
on 0.0.0.0:9876, rerun's default bind address: reachable from every interface, against this
project's rule that nothing serves off 127.0.0.1. This command starts the same viewer with
``--bind 127.0.0.1`` (by hand: ``rerun --bind 127.0.0.1 FILE``). With rerun-sdk 0.41 a viewer that
opens files serves nothing else: the web viewer's HTTP port (9090) opens only with
``--web-viewer`` or ``--serve-web``, which this command never passes (tests/test_view.py runs the
viewer and checks every socket it listens on). The viewer is the pinned rerun-sdk's own binary
(``python -m rerun_cli``), not whichever ``rerun`` is first on PATH. The files are passed as
absolute paths after ``--``, so that none can be read as an option or a URL.
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

from sitl.cli_help import FORMATTER, examples

LOOPBACK = "127.0.0.1"
DEFAULT_PORT = 9876  # rerun's own default for the viewer's gRPC server


def viewer_argv(files: Sequence[str | Path], *, port: int = DEFAULT_PORT) -> list[str]:
    """The command that opens ``files`` in the rerun viewer with its server on 127.0.0.1:``port``."""
    paths = [str(Path(f).absolute()) for f in files]
    return [sys.executable, "-m", "rerun_cli", "--bind", LOOPBACK, "--port", str(int(port)), "--", *paths]


def cmd_view(args: argparse.Namespace) -> int:
    from ground_station.errors import UserError
    from sitl.cli_errors import EXIT_RUNTIME

    for f in args.files:
        if not Path(f).is_file():
            raise UserError(f"{f}: no such recording (give .rrd files, e.g. runs/demo/flight/flight.rrd)")
    if not 1 <= args.port <= 65535:
        raise UserError(f"--port must be in 1..65535, got {args.port}")
    argv = viewer_argv(args.files, port=args.port)
    if args.print_command:
        print(shlex.join(argv))
        return 0
    status = subprocess.call(argv)
    if status != 0:
        print(
            f"mav-gs view: the rerun viewer exited with status {status} (a viewer needs a display; "
            "--print-command shows the command to run elsewhere)",
            file=sys.stderr,
        )
        return EXIT_RUNTIME
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``view`` to the ``mav-gs`` parser."""
    p = subparsers.add_parser(
        "view",
        help="open recordings in the rerun viewer (served on 127.0.0.1 only)",
        description=__doc__,
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-gs view runs/A3-s0/evolution.rrd",
            "mav-gs view flights/a3/flight.rrd runs/A3-s0/evolution.rrd --port 9877",
            "mav-gs view runs/demo/flight/flight.rrd --print-command",
        ),
    )
    p.add_argument("files", nargs="+", metavar="FILE", help="rerun recordings (.rrd)")
    p.add_argument(
        "--port",
        type=int,
        default=DEFAULT_PORT,
        help="port of the viewer's gRPC server on 127.0.0.1 (default: %(default)s)",
    )
    p.add_argument(
        "--print-command", action="store_true", help="print the viewer's command line instead of starting it"
    )
    p.set_defaults(func=cmd_view)
