"""A swarm spread over two "hosts" (``sitl.hosts``): two network namespaces that the test makes
itself, joined by one veth pair with private addresses (10.231.X.1 and .2) that exist only inside
them. Host a (MAVs 0 and 1) runs the target process, whose router listens on a's address; host b
(MAVs 2 and 3) runs its own router on its loopback, linked to a's with the credentials file that
a's launcher wrote. The 4-MAV lockstep episode ends exactly as in the batch world; every process
is gone afterwards, and the namespaces are removed even when the test fails. Skipped (with the
reason) where this machine cannot make network namespaces (``unshare -n`` fails)."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys

import pytest

from maps.loader import load_map
from sitl.hosts_file import load_hosts
from sitl.proc import UsageError
from tests.conftest import (
    REPO,
    batch_reference,
    ensure_warm,
    homing_genome,
    read_outcome,
    save_test_genome,
    strip_swarm_extras,
    wait_for_line,
    wait_no_processes,
    wait_until,
)

PLAIN = load_map("plain")


def _can_unshare() -> str | None:
    try:
        r = subprocess.run(["unshare", "-n", "true"], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"unshare -n: {exc}"
    return None if r.returncode == 0 else f"unshare -n failed: {r.stderr.strip() or r.returncode}"


def _ip(*argv: str) -> None:
    subprocess.run(["ip", *argv], check=True, capture_output=True, timeout=10)


@pytest.fixture
def two_hosts():
    """Namespaces a and b of this test only, a veth pair between them; removed afterwards."""
    why = _can_unshare()
    if why:
        pytest.skip(f"no network namespaces here ({why})")
    tag = f"{os.getpid() % 100000}"
    net = 10 + os.getpid() % 240  # 10.231.<net>.0/24: private, and only inside the namespaces
    ns = {"a": f"msw{tag}a", "b": f"msw{tag}b"}
    addr = {"a": f"10.231.{net}.1", "b": f"10.231.{net}.2"}
    made = []
    try:
        for h in "ab":
            _ip("netns", "add", ns[h])
            made.append(ns[h])
            _ip("-n", ns[h], "link", "set", "lo", "up")
        _ip(
            "link",
            "add",
            f"mswv{tag}a",
            "netns",
            ns["a"],
            "type",
            "veth",
            "peer",
            f"mswv{tag}b",
            "netns",
            ns["b"],
        )
        for h in "ab":
            _ip("-n", ns[h], "addr", "add", f"{addr[h]}/24", "dev", f"mswv{tag}{h}")
            _ip("-n", ns[h], "link", "set", f"mswv{tag}{h}", "up")
        yield ns, addr
    finally:
        for name in made:  # whatever this test left inside its own namespaces goes with them
            left = subprocess.run(["ip", "netns", "pids", name], capture_output=True, text=True, timeout=10)
            for pid in left.stdout.split():
                with contextlib.suppress(ProcessLookupError):
                    os.kill(int(pid), signal.SIGKILL)
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10)


def _hosts_file(path, addr) -> None:
    path.write_text(
        f'[[host]]\nname = "a"\naddress = "{addr["a"]}"\nmavs = [0, 1]\narbiter = true\n\n'
        f'[[host]]\nname = "b"\naddress = "{addr["b"]}"\nmavs = [2, 3]\n'
    )


def _start(ns: str, args: list[str], log) -> subprocess.Popen:
    return subprocess.Popen(
        ["ip", "netns", "exec", ns, sys.executable, "-m", "sitl.swarm", "host", *args],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        stdout=subprocess.PIPE,
        stderr=log,
        start_new_session=True,
    )


def _kill(p: subprocess.Popen) -> None:
    try:
        os.killpg(p.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    p.wait(timeout=10)


@pytest.mark.swarm
def test_swarm_over_two_namespaced_hosts_equals_batch(two_hosts, tmp_path):
    ns, addr = two_hosts
    ensure_warm()
    genome = homing_genome(False, noise=0.5, seed=1, diagonal_m=PLAIN.diagonal_m)
    ref, _ = batch_reference(PLAIN, genome, seed=1, cooperative=False, evader_divisor=None)
    gpath = save_test_genome(tmp_path / "g.npz", genome, False)
    hosts = tmp_path / "hosts.toml"
    _hosts_file(hosts, addr)
    common = ["--hosts", str(hosts), "--genome", str(gpath), "--map", "plain", "--seed", "1"]
    common += ["--command-timeout", "20", "--lost-timeout", "40"]  # a stalled machine is no fault
    creds = tmp_path / "creds"
    logs = {h: open(tmp_path / f"host-{h}.log", "wb") for h in "ab"}
    procs = {}
    try:
        procs["a"] = _start(
            ns["a"],
            [
                *common,
                "--name",
                "a",
                "--credentials-out",
                str(creds),
                "--json",
                "--log-dir",
                str(tmp_path / "a"),
            ],
            logs["a"],
        )
        wait_until(lambda: (creds / "b.json").exists(), "host b's credentials", 120, procs["a"])
        assert (creds / "b.json").stat().st_mode & 0o777 == 0o600
        procs["b"] = _start(
            ns["b"],
            [
                *common,
                "--name",
                "b",
                "--credentials",
                str(creds / "b.json"),
                "--log-dir",
                str(tmp_path / "b"),
            ],
            logs["b"],
        )
        out, _ = procs["a"].communicate(timeout=180)
        assert procs["a"].returncode == 0, (tmp_path / "host-a.log").read_text()
        assert procs["b"].wait(timeout=60) == 0, (tmp_path / "host-b.log").read_text()
    finally:
        for p in procs.values():
            _kill(p)
        for f in logs.values():
            f.close()
    got = read_outcome(tmp_path / "a" / "outcome.json")
    assert got["lost"] == [] and got["failsafe"] == [] and got["late_steps"] == 0
    assert strip_swarm_extras(got) == ref
    # b's MAVs flew through b's own router, linked to a's (its log says so), and nobody is left.
    wait_for_line(tmp_path / "host-b.log", "linking to tcp/" + addr["a"], 1)
    assert not (creds / "b.json").exists()  # the arbiter host deletes the credentials it wrote
    assert wait_no_processes(str(tmp_path)) == []


@pytest.mark.swarm
def test_host_mode_records_through_the_fork_server(tmp_path):
    """``mav-swarm host --record DIR`` (a plan of one host, the arbiter's, on loopback: no namespace
    needed): the vehicles and autopilots are forked by the host's fork servers (the default, as with
    mav-swarm up), the ground station joins the barrier, and DIR holds the outcome, equal to the
    batch world's, flight.rrd and every vehicle's .tlog with its telemetry from state 0."""
    from tests.conftest import tlog_messages

    ensure_warm()
    genome = homing_genome(False, noise=0.5, seed=1, diagonal_m=PLAIN.diagonal_m)
    ref, _ = batch_reference(PLAIN, genome, seed=1, cooperative=False, evader_divisor=None, team_size=2)
    gpath = save_test_genome(tmp_path / "g.npz", genome, False)
    f = tmp_path / "hosts.toml"
    f.write_text('[[host]]\nname = "a"\naddress = "127.0.0.1"\nmavs = [0, 1]\narbiter = true\n')
    rec = tmp_path / "rec"
    r = subprocess.run(
        [sys.executable, "-m", "sitl.swarm", "host", "--hosts", str(f), "--name", "a", "--genome", str(gpath)]
        + ["--map", "plain", "--seed", "1", "--base-port", "0", "--record", str(rec)]
        + ["--command-timeout", "20", "--lost-timeout", "40"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert "fork servers ready" in r.stderr
    assert (rec / "logs" / "forkserver-vehicle.log").exists()
    got = read_outcome(rec / "outcome.json")
    assert got["lost"] == [] and got["failsafe"] == []
    assert strip_swarm_extras(got) == ref
    assert (rec / "flight.rrd").stat().st_size > 0
    for i in range(2):
        pos = tlog_messages(rec / f"mav{i}.tlog", ["GLOBAL_POSITION_INT"])
        assert pos and pos[0].time_boot_ms == 0  # from state 0: the recorder was in the barrier
    assert wait_no_processes(str(tmp_path)) == []


def test_hosts_file_faults_are_one_line(tmp_path):
    bad = {
        "": "no [[host]] table",
        'name = "a"': "unknown key 'name'",
        '[[host]]\nname = "a"\naddress = "10.0.0.1"\nmavs = [0]\n': "exactly one host must have arbiter",
        '[[host]]\nname = "a"\naddress = "nowhere"\nmavs = [0]\narbiter = true\n': "'address' must be",
        '[[host]]\nname = "a"\naddress = "10.0.0.1"\nmavs = [1]\narbiter = true\n': "instances 0 to N-1",
        '[[host]]\nname = "a"\naddress = "10.0.0.1"\nmavs = [0]\narbiter = true\n'
        '[[host]]\nname = "b"\naddress = "10.0.0.2"\nmavs = [0]\n': "already flown by host a",
    }
    for n, (text, want) in enumerate(bad.items()):
        f = tmp_path / f"h{n}.toml"
        f.write_text(text)
        with pytest.raises(UsageError, match=re.escape(want)) as e:
            load_hosts(f)
        assert str(f) in str(e.value) and "\n" not in str(e.value)
    f = tmp_path / "ok.toml"
    _hosts_file(f, {"a": "10.231.0.1", "b": "10.231.0.2"})
    plan = load_hosts(f)
    assert plan.count == 4 and plan.arbiter_host.name == "a" and plan.host("b").mavs == (2, 3)


def _free_tcp_ports(n: int) -> list[int]:
    import socket

    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _got(bus, key: str, timeout_s: float) -> bytes | None:
    """The first delivery on ``key`` within ``timeout_s`` (None: nothing came)."""
    import time

    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        item = bus.get(left)
        if item is not None and item[0] == key:
            return item[1]
    return None


def _keys_until(bus, key: str, timeout_s: float, then_s: float) -> set[str]:
    """Every key delivered until ``key`` arrives (at most ``timeout_s``) and ``then_s`` after it."""
    import time

    seen: set[str] = set()
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        item = bus.get(left)
        if item is None:
            break
        seen.add(item[0])
        if item[0] == key and deadline - time.monotonic() > then_s:
            deadline = time.monotonic() + then_s
    return seen


@pytest.mark.swarm
def test_router_link_is_authenticated_and_limited_to_its_members(tmp_path):
    """On loopback, no namespace needed: host b's router (MAV 1) linked to the arbiter's router
    carries vehicle 1's ready message; the same router with a wrong link password is refused (the
    arbiter's router hears nothing), and through the right link vehicle 1 still cannot publish
    vehicle 0's move (the link's access control covers only the members behind it)."""
    import json

    from sitl.bus import Bus
    from sitl.credentials import Credentials, make_swarm_credentials
    from sitl.hosts import open_host_router
    from sitl.hosts_file import host_bundles

    f = tmp_path / "hosts.toml"
    f.write_text(
        '[[host]]\nname = "a"\naddress = "127.0.0.1"\nmavs = [0]\narbiter = true\n'
        '[[host]]\nname = "b"\naddress = "127.0.0.1"\nmavs = [1]\n'
    )
    plan = load_hosts(f)
    prefix = "mavswarm/hosts-test"
    creds = make_swarm_credentials(2)
    arb_creds, bundles = host_bundles(plan, creds, {"prefix": prefix, "count": 2})
    bundle = json.loads(bundles["b"])
    bundle["members"] = {k: Credentials.from_json(v, k) for k, v in bundle["members"].items()}
    wrong = dict(bundle, link_password="not-the-password")
    pa, pb, pc = _free_tcp_ports(3)
    arbiter = Bus.open_router(pa, prefix, arb_creds, 2)
    k = arbiter.keys
    for key in (k.ready_of("vehicle", 1), k.move(0), k.move(1)):
        arbiter.subscribe(key)
    opened = [arbiter]
    try:
        bad_router = open_host_router(wrong, pc, upstream=f"127.0.0.1:{pa}")
        opened.append(bad_router)
        v_bad = Bus.open_client(pc, prefix, creds["vehicle1"], connect_timeout_s=10)
        opened.append(v_bad)
        for _ in range(30):  # as long as the good link below takes to come up, and more
            v_bad.publish(k.ready_of("vehicle", 1), b"vehicle/1/1")
            assert _got(arbiter, k.ready_of("vehicle", 1), 0.1) is None

        router = open_host_router(bundle, pb, upstream=f"127.0.0.1:{pa}")
        opened.append(router)
        v1 = Bus.open_client(pb, prefix, creds["vehicle1"], connect_timeout_s=10)
        opened.append(v1)
        got = None
        for _ in range(100):  # the link comes up within a few retries
            v1.publish(k.ready_of("vehicle", 1), b"vehicle/1/2")
            got = _got(arbiter, k.ready_of("vehicle", 1), 0.1)
            if got is not None:
                break
        assert got == b"vehicle/1/2"
        for _ in range(5):
            v1.publish(k.move(0), b"forged")
            v1.publish(k.move(1), b"its own")
        seen = _keys_until(arbiter, k.move(1), 5.0, then_s=1.0)
        assert k.move(1) in seen  # the link carries its members' keys
        assert k.move(0) not in seen  # and no other's (sent before and with them)
    finally:
        for s in reversed(opened):
            s.close()


@pytest.mark.swarm
def test_a_host_without_its_link_stops_with_one_line(tmp_path):
    """Host b with a credentials file whose arbiter never starts: after --link-timeout it stops
    with one line (exit status 2), and its vehicle and autopilot go with it."""
    from sitl.credentials import make_swarm_credentials, write_secret_file
    from sitl.hosts_file import host_bundles
    from sitl.swarm import pick_base_port

    ensure_warm()
    genome = homing_genome(False, noise=0.5, seed=1, diagonal_m=PLAIN.diagonal_m)
    gpath = save_test_genome(tmp_path / "g.npz", genome, False)
    f = tmp_path / "hosts.toml"
    f.write_text(
        '[[host]]\nname = "a"\naddress = "127.0.0.1"\nmavs = [0]\narbiter = true\n'
        '[[host]]\nname = "b"\naddress = "127.0.0.1"\nmavs = [1]\n'
    )
    scenario = _flown_record(gpath, 2)
    base = pick_base_port(2)
    where = {"prefix": "mavswarm/nolink", "base_port": base, "zenoh_port": base + 9, "count": 2}
    _, bundles = host_bundles(
        load_hosts(f), make_swarm_credentials(2), {**where, "scenario": scenario, "seed": 1}
    )
    write_secret_file(tmp_path / "b.json", bundles["b"])
    r = subprocess.run(
        [sys.executable, "-m", "sitl.swarm", "host", "--hosts", str(f), "--name", "b", "--genome", str(gpath)]
        + ["--map", "plain", "--seed", "1", "--credentials", str(tmp_path / "b.json"), "--link-timeout", "3"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2, r.stderr
    assert (
        r.stderr.strip().splitlines()[-1].startswith("mav-swarm: error: no link to the arbiter host's router")
    )
    assert wait_no_processes(str(tmp_path)) == []


def _flown_record(gpath, count: int) -> dict:
    """The scenario record a host launcher flies for ``--map plain --seed 1`` with this genome."""
    import argparse

    from autopilot.genome_file import load_genome
    from sitl.hosts import add_host_parser
    from sitl.scenario_args import scenario_with_genome

    p = argparse.ArgumentParser()
    add_host_parser(p.add_subparsers())
    a = p.parse_args(
        ["host", "--hosts", "x", "--name", "b", "--genome", str(gpath), "--map", "plain", "--seed", "1"]
    )
    gf = load_genome(a.genome)
    sc = scenario_with_genome(
        a, gf.scenario, source=a.genome, tag_trigger=gf.tag_trigger, cooperative=gf.cooperative
    ).scenario
    return sc.world.replace(team_size=count).to_record()


def test_the_arbiter_routers_zenoh_id_is_one_zenoh_accepts_whatever_is_drawn():
    """zenoh refuses an id whose hex text starts with 0; a draw of zero bytes must still give a
    valid one (a plain token_hex failed one host start in 16)."""
    import zenoh

    from sitl.hosts_file import router_zid

    for fill in (0x00, 0x0F, 0x7F, 0xFF):
        zid = router_zid(lambda n, fill=fill: bytes([fill]) * n)
        assert len(zid) == 32 and zid[0] != "0"
        zenoh.Config().insert_json5("id", f'"{zid}"')  # raises zenoh.ZError for an invalid id
    with pytest.raises(zenoh.ZError):
        zenoh.Config().insert_json5("id", '"' + "0c" * 16 + '"')  # the refusal the test guards against
