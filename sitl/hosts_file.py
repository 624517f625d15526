"""The hosts file of a swarm spread over several hosts (``sitl.hosts``) and the credentials each
host's launcher gets: ``load_hosts`` checks the file whole (one line naming the file and the key
of the first fault); ``host_bundles`` makes, for every host but the arbiter's, the text of its
credentials file (its router's link user and password, its members' own credentials, where the
swarm is and what it flies) and the arbiter's credentials with those link users;
``read_bundle`` reads one back on its host."""

from __future__ import annotations

import dataclasses
import ipaddress
import json
import re
import secrets
import tomllib
from dataclasses import dataclass
from pathlib import Path

from sitl.proc import UsageError

HOST_KEYS = {"name", "address", "mavs", "arbiter"}
NAME_RE = re.compile(r"^[A-Za-z0-9_-]{1,32}$")


@dataclass(frozen=True)
class Host:
    name: str
    address: str
    mavs: tuple[int, ...]
    arbiter: bool


@dataclass(frozen=True)
class HostsPlan:
    hosts: tuple[Host, ...]
    source: str

    @property
    def count(self) -> int:
        return sum(len(h.mavs) for h in self.hosts)

    @property
    def arbiter_host(self) -> Host:
        return next(h for h in self.hosts if h.arbiter)

    def host(self, name: str) -> Host:
        for h in self.hosts:
            if h.name == name:
                return h
        raise UsageError(
            f"--name {name}: no such host in {self.source} ({', '.join(h.name for h in self.hosts)})"
        )


def load_hosts(path: str | Path) -> HostsPlan:
    """The hosts file, checked whole: one line naming the file and the key of the first fault."""
    src = str(path)
    try:
        doc = tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise UsageError(f"--hosts {src}: cannot read ({exc.strerror or exc})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"--hosts {src}: not TOML ({exc})") from None
    extra = set(doc) - {"host"}
    if extra:
        raise UsageError(f"{src}: unknown key {sorted(extra)[0]!r} (only [[host]] tables)")
    rows = doc.get("host")
    if not isinstance(rows, list) or not rows:
        raise UsageError(f"{src}: no [[host]] table")
    hosts, seen_mavs = [], {}
    for n, row in enumerate(rows):
        where = f"{src}: host {n + 1}"
        if not isinstance(row, dict):
            raise UsageError(f"{where}: not a table")
        if set(row) - HOST_KEYS:
            raise UsageError(f"{where}: unknown key {sorted(set(row) - HOST_KEYS)[0]!r}")
        name, addr, mavs, arb = (
            row.get("name"),
            row.get("address"),
            row.get("mavs"),
            row.get("arbiter", False),
        )
        if not isinstance(name, str) or not NAME_RE.match(name):
            raise UsageError(f"{where}: 'name' must be 1-32 letters, digits, '-' or '_', got {name!r}")
        try:
            ip = ipaddress.IPv4Address(addr if isinstance(addr, str) else "")
        except ValueError:
            raise UsageError(f"{where} ({name}): 'address' must be an IPv4 address, got {addr!r}") from None
        if ip.is_unspecified or ip.is_multicast:
            raise UsageError(f"{where} ({name}): 'address' {addr} is not one host's address")
        if not isinstance(mavs, list) or not all(
            isinstance(i, int) and not isinstance(i, bool) for i in mavs
        ):
            raise UsageError(f"{where} ({name}): 'mavs' must be a list of MAV instances, got {mavs!r}")
        if not isinstance(arb, bool):
            raise UsageError(f"{where} ({name}): 'arbiter' must be true or false, got {arb!r}")
        for i in mavs:
            if i in seen_mavs:
                raise UsageError(f"{where} ({name}): MAV {i} is already flown by host {seen_mavs[i]}")
            seen_mavs[i] = name
        hosts.append(Host(name, str(ip), tuple(sorted(mavs)), arb))
    names = [h.name for h in hosts]
    if len(set(names)) != len(names):
        raise UsageError(f"{src}: two hosts named {next(x for x in names if names.count(x) > 1)!r}")
    if sum(h.arbiter for h in hosts) != 1:
        raise UsageError(f"{src}: exactly one host must have arbiter = true")
    if sorted(seen_mavs) != list(range(len(seen_mavs))) or not seen_mavs:
        raise UsageError(f"{src}: the hosts' 'mavs' must be the instances 0 to N-1, each once")
    return HostsPlan(tuple(hosts), src)


def link_user(host: Host) -> str:
    return f"host-{host.name}"


def router_zid(draw=secrets.token_bytes) -> str:
    """A random zenoh id (16 bytes as 32 hex digits) that zenoh accepts: it refuses one whose hex
    text starts with 0 ("Leading 0s are not valid"), which a plain ``token_hex(16)`` gives one
    time in 16, so the top bit is set."""
    b = bytearray(draw(16))
    b[0] |= 0x80
    return b.hex()


def host_bundles(plan: HostsPlan, creds: dict, where: dict) -> tuple[dict, dict[str, str]]:
    """(the arbiter's credentials with the link users, {host name: its credentials file's text})
    for every host but the arbiter's. ``where``: the swarm's prefix, ports, scenario and seed."""
    arb = plan.arbiter_host
    zid = router_zid()  # the arbiter router's zenoh id, which the host routers' ACL names
    links, lines, bundles = {}, [], {}
    for h in plan.hosts:
        if h.arbiter:
            continue
        user, password = link_user(h), secrets.token_hex(24)
        links[user] = list(h.mavs)
        lines.append(f"{user}:{password}\n")
        members = {f"{r}{i}": creds[f"{r}{i}"].to_json() for i in h.mavs for r in ("vehicle", "autopilot")}
        bundles[h.name] = json.dumps(
            {
                "host": h.name,
                "link_user": user,
                "link_password": password,
                "arbiter_address": arb.address,
                "arbiter_zid": zid,
                "swarm": where,
                "members": members,
            }
        )
    a = creds["arbiter"]
    arbiter = dataclasses.replace(
        a, dictionary=(a.dictionary or "") + "".join(lines), swarm={"links": links, "zid": zid}
    )
    return arbiter, bundles


def read_bundle(path: str, plan: HostsPlan, me: Host) -> dict:
    from sitl.credentials import Credentials, SecretsError

    try:
        d = json.loads(Path(path).read_text())
        if d["host"] != me.name:
            raise ValueError(f"it is host {d['host']}'s, not {me.name}'s")
        d["members"] = {k: Credentials.from_json(v, f"{path}: {k}") for k, v in d["members"].items()}
        if set(d["members"]) != {f"{r}{i}" for i in me.mavs for r in ("vehicle", "autopilot")}:
            raise ValueError(f"its members are not those of host {me.name} in {plan.source}")
        for key in ("link_user", "link_password", "arbiter_address", "arbiter_zid", "swarm"):
            d[key]  # noqa: B018 - a missing key is the fault reported
    except OSError as exc:
        raise UsageError(f"--credentials {path}: cannot read ({exc.strerror or exc})") from None
    except (ValueError, KeyError, TypeError, SecretsError) as exc:
        raise UsageError(f"--credentials {path}: not this host's credentials ({exc})") from None
    if d["arbiter_address"] != plan.arbiter_host.address:
        raise UsageError(
            f"--credentials {path}: made for another hosts file (arbiter at {d['arbiter_address']})"
        )
    return d
