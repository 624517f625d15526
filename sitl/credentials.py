"""The swarm's credentials: made at random by ``mav-swarm up`` for one swarm, handed to each child
through a pipe it inherits, never on a command line, in the environment or in a file that
outlives the moment it is needed.

Threat model: another process on this machine that does not hold the swarm's credentials (here
everything runs as root, so file modes alone protect nothing). With them it is a member; without
them the zenoh router refuses its session (user/password authentication), the router's access
control lets each member publish and subscribe only its role's keys (``sitl.bus_config.swarm_acl``),
every bus message carries an HMAC under the swarm's bus key (``sitl.bus.Bus``) and the link
between each vehicle and its autopilot is MAVLink 2 signed with a key of its own.

What a child receives (one JSON object, read to EOF from ``--secrets-fd N``):

  role, instance        who it is ("arbiter", "vehicle", "autopilot", "gs")
  user, password        its zenoh credentials (the arbiter: the router's own)
  bus_key               hex, the HMAC key of every bus message
  link_key              hex, the MAVLink signing key of vehicle i <-> autopilot i (those two only)
  dictionary            the arbiter only: every member's "user:password" line, for the router
  swarm                 where the swarm is (prefix, base_port, zenoh_port, count) and what it
                        flies (scenario, seed): in a file made for a tool that attaches to it
                        (``--export-credentials``)

The arbiter writes the dictionary to a private file only for the call that opens the router and
deletes it at once (zenoh reads it then). ``write_credentials_file`` writes a member's credentials
for a tool the user attaches (``mav-swarm up --export-credentials DIR``, mode 0600, deleted by the
launcher at exit): ``mav-gs fly --credentials DIR/gs.json`` records a running swarm.
"""

from __future__ import annotations

import json
import os
import secrets
import tempfile
from dataclasses import dataclass
from pathlib import Path

ROLES = ("arbiter", "vehicle", "autopilot", "gs")
KEY_BYTES = 32


class SecretsError(ValueError):
    """Credentials that cannot be read: one line for the user."""

    user_facing = True


@dataclass(frozen=True)
class Credentials:
    role: str
    instance: int
    user: str
    password: str
    bus_key: bytes
    link_key: bytes | None = None
    dictionary: str | None = None
    swarm: dict | None = None

    def to_json(self) -> str:
        d = {
            "role": self.role,
            "instance": self.instance,
            "user": self.user,
            "password": self.password,
            "bus_key": self.bus_key.hex(),
        }
        if self.link_key is not None:
            d["link_key"] = self.link_key.hex()
        if self.dictionary is not None:
            d["dictionary"] = self.dictionary
        if self.swarm is not None:
            d["swarm"] = self.swarm
        return json.dumps(d)

    @classmethod
    def from_json(cls, text: str, source: str) -> Credentials:
        try:
            d = json.loads(text)
            role, inst = str(d["role"]), int(d["instance"])
            if role not in ROLES:
                raise ValueError(f"unknown role {role!r}")
            link = d.get("link_key")
            swarm = d.get("swarm")
            if swarm is not None and not isinstance(swarm, dict):
                raise ValueError("'swarm' is not a table")
            return cls(
                role,
                inst,
                str(d["user"]),
                str(d["password"]),
                bytes.fromhex(d["bus_key"]),
                bytes.fromhex(link) if link is not None else None,
                d.get("dictionary"),
                swarm,
            )
        except (ValueError, KeyError, TypeError) as exc:
            raise SecretsError(f"{source}: not the swarm's credentials ({exc})") from None


def user_of(role: str, instance: int) -> str:
    """The zenoh user name of a member: its role and instance ("vehicle3"; "gs", "arbiter")."""
    return role if role in ("arbiter", "gs") else f"{role}{int(instance)}"


def make_swarm_credentials(count: int) -> dict[str, Credentials]:
    """Fresh random credentials of one swarm, by child name ("arbiter", "vehicle0", "autopilot0",
    ..., "gs"): every password, the bus key and each vehicle-autopilot link key drawn from the
    operating system's CSPRNG, so that no two swarms share any of them."""
    bus_key = secrets.token_bytes(KEY_BYTES)
    out: dict[str, Credentials] = {}
    members = [("vehicle", i) for i in range(count)] + [("autopilot", i) for i in range(count)] + [("gs", 0)]
    links = {i: secrets.token_bytes(KEY_BYTES) for i in range(count)}
    for role, i in members:
        name = user_of(role, i)
        out[f"{role}{i}" if role != "gs" else "gs"] = Credentials(
            role,
            i,
            name,
            secrets.token_hex(24),
            bus_key,
            links[i] if role in ("vehicle", "autopilot") else None,
        )
    dictionary = "".join(f"{c.user}:{c.password}\n" for c in out.values())
    out["arbiter"] = Credentials("arbiter", 0, "arbiter", secrets.token_hex(24), bus_key, None, dictionary)
    return out


def pipe_for_child(creds: Credentials) -> int:
    """The read end of a pipe that holds ``creds`` (closed after the write: the child reads to EOF).
    Pass it to the child with ``pass_fds`` and ``--secrets-fd N``, then close it here."""
    data = creds.to_json().encode()
    r, w = os.pipe()
    try:
        if len(data) > 60000:  # a pipe buffer holds 64 KiB: larger would block this write
            raise SecretsError(f"credentials of {creds.user} too large for a pipe ({len(data)} bytes)")
        os.write(w, data)
    finally:
        os.close(w)
    return r


def read_secrets_fd(fd: int) -> Credentials:
    """A child's credentials from the inherited pipe ``fd`` (closed afterwards)."""
    try:
        with os.fdopen(int(fd), "rb", closefd=True) as fh:
            text = fh.read().decode()
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise SecretsError(f"--secrets-fd {fd}: cannot read the swarm's credentials ({exc})") from None
    return Credentials.from_json(text, f"--secrets-fd {fd}")


def write_credentials_file(path: Path, creds: Credentials) -> Path:
    """A member's credentials in a file (``mav-swarm up --export-credentials DIR``; the ground
    station's is what ``mav-gs fly --credentials FILE`` reads): created with mode 0600, refusing to
    replace an existing file, and never seen half-written. Whoever can read it can join the swarm as that member."""
    return write_secret_file(path, creds.to_json())


def write_secret_file(path: Path, text: str) -> Path:
    """``text`` in a new file of mode 0600 (``write_credentials_file``; a host's credentials of
    ``sitl.hosts``), refusing to replace an existing file, never seen half-written."""
    path = Path(path)
    # Written whole beside it (mkstemp: mode 0600), then hard-linked into place, which fails if
    # the name exists: a reader never sees half a file, and nothing is replaced.
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.link(tmp, path)
    finally:
        os.unlink(tmp)
    return path


def read_credentials_file(path: Path) -> Credentials:
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise SecretsError(f"{path}: cannot read ({exc.strerror or exc})") from None
    return Credentials.from_json(text, str(path))
