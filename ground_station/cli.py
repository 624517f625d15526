"""``mav-gs``: the ground station's command line. Each sub-command lives in its own module with a
``register(subparsers)`` function; this file only wires them and turns every error a user or the
machine can cause into one clear line on stderr, with the exit statuses of ``sitl.cli_errors``:
2 for bad input (``UserError`` and the ``user_facing`` ValueErrors, which name the flag, the file
and its field or key), 1 when the system refused a read or write (the line names the path) or
memory ran out, 130 for Ctrl-C. The command modules, and with them numpy, numba and rerun, are
imported inside that net, so a Ctrl-C during the imports prints one line too."""

import argparse
import io
import os
import signal
import sys
import threading

from ground_station.errors import UserError
from sitl.cli_errors import (
    EXIT_BROKEN_PIPE,
    EXIT_INTERRUPTED,
    EXIT_RUNTIME,
    EXIT_USAGE,
    memory_error_line,
    os_error_line,
)
from sitl.cli_help import FORMATTER, add_version, examples


def _command_modules() -> tuple:
    """The sub-command modules, in the order --help lists them. Imported here, not at the top, so
    that ``main`` imports them (and numpy, numba and rerun with them) inside its Ctrl-C net."""
    from ground_station import (
        demo_cmd,
        evolve_cmd,
        experiments_cmd,
        fly_cmd,
        genome_cmd,
        keygen_cmd,
        map_cmd,
        reality_gap_cmd,
        replay_cmd,
        reproduce_cmd,
        runs_cmd,
        signals_cmd,
        transfer_cmd,
        view_cmd,
        warm_cmd,
    )

    return (
        demo_cmd,
        map_cmd,
        genome_cmd,
        replay_cmd,
        evolve_cmd,
        experiments_cmd,
        fly_cmd,
        warm_cmd,
        reproduce_cmd,
        runs_cmd,
        reality_gap_cmd,
        signals_cmd,
        transfer_cmd,
        view_cmd,
        keygen_cmd,
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mav-gs",
        description="mavswarm ground station: maps, genomes, evolution, replays and swarm flights.\n"
        "`mav-gs COMMAND --help` describes each command.",
        epilog=examples(
            "mav-gs demo                                   # evolve briefly, fly the team, write recordings",
            "mav-gs evolve --experiment A3 --seed 0        # one evolution run into runs/A3-s0",
            "mav-gs replay runs/A3-s0/best.npz --seed 7    # fly one episode of the best team",
            "mav-gs map show downtown --out downtown.png",
        ),
        formatter_class=FORMATTER,
    )
    add_version(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module in _command_modules():
        module.register(sub)
    return parser


def quiet_closed_stdout() -> None:
    """After a BrokenPipeError on stdout: point stdout at /dev/null, so that the interpreter's
    final flush of what is still buffered fails no more (Python's own advice in the signal
    module's docs)."""
    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (OSError, ValueError):  # no file descriptor behind sys.stdout (captured in-process)
        pass


class _SigintDuringImports:
    """While the command modules are imported: note that a SIGINT arrived, then raise
    KeyboardInterrupt as Python's own handler does. numpy's C initialisation turns a
    KeyboardInterrupt raised inside it into ``ImportError: numpy._core.multiarray failed to
    import`` (printing the KeyboardInterrupt's traceback on the way), and a half-imported module
    can fail later in other ways; once a SIGINT is noted, whatever the imports raise (or their
    finishing anyway) is that Ctrl-C, and what they printed to stderr is dropped (otherwise it is
    passed on: import-time warnings). A SIGINT that is ignored (a background job) stays ignored."""

    def __init__(self) -> None:
        self.seen = False
        self._previous = None
        self._stderr = None

    def _handler(self, signum, frame) -> None:  # noqa: ANN001
        self.seen = True
        raise KeyboardInterrupt

    def __enter__(self) -> "_SigintDuringImports":
        if (
            threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGINT) is signal.default_int_handler
        ):
            self._previous = signal.signal(signal.SIGINT, self._handler)
            self._stderr, sys.stderr = sys.stderr, io.StringIO()
        return self

    def __exit__(self, kind, exc, tb) -> bool:  # noqa: ANN001
        if self._previous is not None:
            held, sys.stderr = sys.stderr, self._stderr
            signal.signal(signal.SIGINT, self._previous)
            if not self.seen:
                sys.stderr.write(held.getvalue())
        if self.seen:
            raise KeyboardInterrupt from None
        return False


def main(argv: list[str] | None = None) -> int:
    try:
        with _SigintDuringImports():
            parser = build_parser()  # imports every command module, numpy, numba, shapely, rerun
        args = parser.parse_args(argv)
        rc = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, inside the net, not at the interpreter's exit
        return rc
    except KeyboardInterrupt:
        print("mav-gs: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except UserError as exc:
        print(f"mav-gs: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ValueError as exc:  # MapError, ConfigError, GenomeError subclass ValueError with clear text
        if getattr(exc, "user_facing", False):
            print(f"mav-gs: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
        raise
    except BrokenPipeError:  # stdout went away (`mav-gs ... | head`): nothing to say, and nowhere to say it
        quiet_closed_stdout()
        return EXIT_BROKEN_PIPE
    except OSError as exc:
        print(f"mav-gs: error: {os_error_line(exc)}", file=sys.stderr)
        return EXIT_RUNTIME
    except MemoryError as exc:
        print(f"mav-gs: error: {memory_error_line(exc)}", file=sys.stderr)
        return EXIT_RUNTIME


if __name__ == "__main__":
    sys.exit(main())
