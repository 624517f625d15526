"""``mav-gs keygen --out FILE``: a MAVLink 2 signing key for ``mav-swarm up --signing-key FILE``.

The file holds a random passphrase (32 hex digits from the operating system's CSPRNG), created
with mode 0600. The key is its SHA-256, as ``sitl.mavlink_io.load_signing_key`` reads it and as
MAVProxy's ``signing setup PASSPHRASE`` makes it, so the swarm, ``mav-gs fly --signing-key FILE``
and MAVProxy share one key without handling raw bytes."""

import argparse
import os
import secrets
import sys

from ground_station.errors import UserError
from sitl.cli_help import FORMATTER, examples


def _keygen(args: argparse.Namespace) -> int:
    passphrase = secrets.token_hex(16)
    try:
        fd = os.open(args.out, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise UserError(f"{args.out}: exists (a key is never overwritten; remove it first)") from None
    with os.fdopen(fd, "w") as fh:
        fh.write(passphrase + "\n")
    print(
        f"mav-gs keygen: wrote {args.out} (mode 0600). Use it with mav-swarm up --signing-key {args.out} and "
        f"mav-gs fly --signing-key {args.out}; in MAVProxy: module load signing, then signing setup "
        f"$(cat {args.out})",
        file=sys.stderr,
    )
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "keygen",
        help="make a MAVLink 2 signing key file (for --signing-key and MAVProxy)",
        description=__doc__,
        formatter_class=FORMATTER,
        epilog=examples(
            "mav-gs keygen --out key.txt",
            "mav-gs keygen --out creds/key.txt     # then mav-swarm up ... --signing-key creds/key.txt",
        ),
    )
    p.add_argument("--out", required=True, metavar="FILE", help="the key file to create (never overwritten)")
    p.set_defaults(func=_keygen)
