"""The swarm bus's zenoh configuration, key names and access control (the session itself:
``sitl.bus``).

Topology: the target process (``sitl.arbiter``) opens a zenoh *router* that listens on exactly
one endpoint, ``tcp/127.0.0.1:PORT``; every other process (vehicles, autopilots, ground
station) is a zenoh *client* that connects to that endpoint and listens on none. Multicast and
gossip scouting are off, shared memory is off (everything goes over the TCP link) and the
admin space stays closed, so nothing is reachable or reached beyond loopback.

A closed bus (what ``mav-swarm up`` opens, with ``sitl.credentials``): the router admits only
sessions that authenticate with a member's user and password, and its access control
(``swarm_acl``, default deny) lets each member declare subscribers on and receive only its role's
keys and publish only its own (vehicle i: state in, move/i and ready/vehicle/i out; autopilot i:
broadcast and signal/* in, ready/autopilot/i and signal/i out; ground station: trace and final in, ready/gs/0 and final_ack
out); the arbiter's own session is the router and publishes the rest. Every payload also carries
an HMAC tag under the swarm's bus key (``sitl.bus``). Started by hand without credentials, the
processes use an open bus (tests that take the swarm apart; never by default).

Keys, under a per-swarm prefix (``mavswarm/<id>``), so two swarms can share a router:
  <p>/ready/<role>/<i>  participant -> arbiter  "role/instance/pid", repeated until the start
  <p>/state          arbiter -> vehicles     state k: true positions (float64), end reasons
  <p>/broadcast      arbiter -> autopilots   target broadcast k (degE7, state) and every MAV's
                                             own broadcast position (degE7) and flying flag
  <p>/move/<i>       vehicle i -> arbiter    what vehicle i did in step k (phases 2-3)
  <p>/signal/<i>     autopilot i -> autopilots  its signals of step k (``sitl.signal_msg``),
                                             with world.signals >= 1; never relayed by the arbiter,
                                             which only listens (its router's own subscriber: no
                                             member grant) to record them in its trace
  <p>/trace          arbiter -> ground station  each resolved step: what step k sensed and
                                             decided (with signals, what each MAV sent) and state
                                             k + 1 (``sitl.bus_messages.TraceRowMsg``), so that
                                             a recorder keeps the flight if the arbiter dies
  <p>/final          arbiter -> anyone       outcome JSON + trace (.npz bytes) at the end (also
                                             when interrupted: the outcome then says so)
  <p>/final_ack      ground station -> arbiter, once it has stored the final message
"""

from __future__ import annotations

import json

import zenoh

DEFAULT_PREFIX = "mavswarm/default"
CONNECT_TIMEOUT_S = 60.0  # a big swarm starts slowly on two cores


class Keys:
    def __init__(self, prefix: str):
        p = prefix.rstrip("/")
        self.prefix = p
        self.ready = f"{p}/ready/**"
        self.state = f"{p}/state"
        self.broadcast = f"{p}/broadcast"
        self.move_all = f"{p}/move/*"
        self.signal_all = f"{p}/signal/*"
        self.trace = f"{p}/trace"
        self.final = f"{p}/final"
        self.final_ack = f"{p}/final_ack"

    def move(self, i: int) -> str:
        return f"{self.prefix}/move/{int(i)}"

    def signal(self, i: int) -> str:
        return f"{self.prefix}/signal/{int(i)}"

    def ready_of(self, role: str, i: int) -> str:
        return f"{self.prefix}/ready/{role}/{int(i)}"


def router_config(
    port: int,
    *,
    dictionary_file: str | None = None,
    acl: dict | None = None,
    user: str = "arbiter",
    password: str | None = None,
    listen: tuple[str, ...] = ("127.0.0.1",),
    connect: tuple[str, ...] = (),
    zid: str | None = None,
) -> zenoh.Config:
    """A router listening on ``port`` of each address in ``listen`` (loopback only unless a hosts
    file names another, ``sitl.hosts``), linked to the routers at ``connect`` ("ADDR:PORT", the
    arbiter host's router, with this router's user and password); ``zid``: its zenoh id, so that
    a linked router's access control can name it."""
    c = _base_config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("listen/endpoints", json.dumps([f"tcp/{a}:{int(port)}" for a in listen]))
    c.insert_json5("listen/exit_on_failure", "true")
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/{a}" for a in connect]))
    if connect:  # the arbiter host's router may still be starting: keep trying
        c.insert_json5("connect/exit_on_failure", "false")
        c.insert_json5(
            "connect/retry", '{"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}'
        )
    if zid is not None:
        c.insert_json5("id", json.dumps(zid))
    if dictionary_file is not None:
        c.insert_json5(
            "transport/auth/usrpwd",
            json.dumps({"user": user, "password": password or "", "dictionary_file": dictionary_file}),
        )
    if acl is not None:
        c.insert_json5("access_control", json.dumps(acl))
    return c


def client_config(
    port: int,
    *,
    user: str | None = None,
    password: str | None = None,
    connect_timeout_s: float = CONNECT_TIMEOUT_S,
) -> zenoh.Config:
    c = _base_config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{int(port)}"]))
    c.insert_json5("connect/timeout_ms", str(int(connect_timeout_s * 1000)))
    c.insert_json5("connect/exit_on_failure", "true")
    c.insert_json5(
        "connect/retry", '{"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 2}'
    )
    c.insert_json5("listen/endpoints", "[]")
    if user is not None:
        c.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password or ""}))
    return c


def member_keys(prefix: str, role: str, i: int) -> tuple[list[str], list[str]]:
    """The keys member (``role``, ``i``) may subscribe to and those it may publish (``swarm_acl``)."""
    k = Keys(prefix)
    if role == "vehicle":
        return [k.state], [k.move(i), k.ready_of("vehicle", i)]
    if role == "autopilot":
        return [k.broadcast, k.signal_all], [k.ready_of("autopilot", i), k.signal(i)]
    return [k.trace, k.final], [k.ready_of("gs", 0), k.final_ack]


def swarm_acl(prefix: str, count: int, links: tuple = ()) -> dict:
    """The router's access control for a swarm of ``count`` under ``prefix`` (module docstring):
    default deny; per member, the keys it may subscribe to (declare, and receive) and publish.
    ``links``: (subject, {"usernames" or "zids": [...]}, subs, pubs) of linked routers
    (``sitl.hosts``), each granted only the keys of the members behind it."""
    rules, subjects, policies = [], [], []

    def grant(subject: str, users, subs: list[str], pubs: list[str], told: tuple = ()) -> None:
        # told: wider keys whose subscriber declarations the member's publishers must also see
        # (autopilot i publishes signal/i; its teammates subscribe to signal/*)
        ids = []
        for n, key in enumerate(subs):
            ids += [f"{subject}-sub{n}-decl", f"{subject}-sub{n}-recv"]
            rules.append(
                {
                    "id": ids[-2],
                    "permission": "allow",
                    "flows": ["ingress"],
                    "messages": ["declare_subscriber"],
                    "key_exprs": [key],
                }
            )
            rules.append(
                {
                    "id": ids[-1],
                    "permission": "allow",
                    "flows": ["egress"],
                    "messages": ["put"],
                    "key_exprs": [key],
                }
            )
        for n, key in enumerate(pubs):
            # The put itself, and the router's subscriber declarations on that key: a client's
            # publisher learns from them that someone listens, and drops its puts until it knows.
            ids += [f"{subject}-pub{n}", f"{subject}-pub{n}-subs"]
            rules.append(
                {
                    "id": ids[-2],
                    "permission": "allow",
                    "flows": ["ingress"],
                    "messages": ["put"],
                    "key_exprs": [key],
                }
            )
            rules.append(
                {
                    "id": ids[-1],
                    "permission": "allow",
                    "flows": ["egress"],
                    "messages": ["declare_subscriber"],
                    "key_exprs": [key],
                }
            )
        if told:
            ids.append(f"{subject}-told")
            rules.append(
                {
                    "id": ids[-1],
                    "permission": "allow",
                    "flows": ["egress"],
                    "messages": ["declare_subscriber"],
                    "key_exprs": list(told),
                }
            )
        subjects.append({"id": subject, **(users if isinstance(users, dict) else {"usernames": users})})
        policies.append({"rules": ids, "subjects": [subject]})

    told = (Keys(prefix).signal_all,)  # what an autopilot's signal publisher must see declared (above)
    for i in range(count):
        grant(f"vehicle{i}", [f"vehicle{i}"], *member_keys(prefix, "vehicle", i))
        grant(f"autopilot{i}", [f"autopilot{i}"], *member_keys(prefix, "autopilot", i), told=told)
    grant("gs", ["gs"], *member_keys(prefix, "gs", 0))
    for subject, who, subs, pubs in links:  # a linked router carries its autopilots' signals too
        grant(subject, who, subs, pubs, told=told)
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def link_grants(prefix: str, links: dict, by: str, mirror: bool = False) -> tuple:
    """``swarm_acl`` grants of linked routers: ``links`` maps a router's user name (``by`` =
    "usernames") or zenoh id ("zids") to the instances of the vehicle/autopilot pairs behind it.
    ``mirror``: the grant of the arbiter host's router as seen from a host router, which publishes
    what the members behind this router subscribe to, and the reverse."""
    out = []
    for n, (who, instances) in enumerate(sorted(links.items())):
        subs, pubs = [], []
        for i in instances:
            for role in ("vehicle", "autopilot"):
                s, p = member_keys(prefix, role, int(i))
                subs += [x for x in s if x not in subs]
                pubs += [x for x in p if x not in pubs]
        out.append((f"link{n}", {by: [who]}, *((pubs, subs) if mirror else (subs, pubs))))
    return tuple(out)


def _base_config() -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("scouting/delay", "0")  # nothing to scout for: do not wait in open()
    c.insert_json5("transport/shared_memory/enabled", "false")
    c.insert_json5("adminspace/enabled", "false")
    return c
