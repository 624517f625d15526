"""The swarm's zenoh bus session (``Bus``): one zenoh session per process, the inbox its
subscriptions deliver into, the HMAC tags of a closed bus, and the ready barrier's announcements.

Its configuration, key names and access control are ``sitl.bus_config``; the binary messages of
the lockstep that travel on it, ``sitl.bus_messages``.

Every publication the lockstep depends on is reliable with blocking congestion control. On a
closed bus (``sitl.bus_config``, ``sitl.credentials``) every payload also carries an HMAC-SHA256
tag (``TAG_BYTES``) over its key and bytes under the swarm's bus key; a receiver drops a message
whose tag does not verify and counts it (``Bus.refused``).

Ready barrier: each participant publishes "role/instance/pid" on ``<p>/ready/<role>/<i>``
(``ReadyAnnouncer``), repeated until the start, for the arbiter (``sitl.arbiter_ready``).
"""

from __future__ import annotations

import hmac
import os
import queue
import tempfile
import time

import zenoh

from sitl.bus_config import CONNECT_TIMEOUT_S, Keys, client_config, link_grants, router_config, swarm_acl

TAG_BYTES = 16  # truncated HMAC-SHA256 after every payload of a closed bus


class BusError(ValueError):
    """The zenoh bus could not be opened: one line for the user."""

    user_facing = True


def _first_line(exc: Exception) -> str:
    return str(exc).splitlines()[0].split(" at /")[0] if str(exc) else type(exc).__name__


class Bus:
    """One zenoh session; subscriptions deliver (key, payload bytes) into one thread-safe inbox
    (a zenoh callback puts, the process's main loop takes: the lowest-latency hand-over that
    zenoh-python offers, measured). With ``bus_key`` every publication is tagged and every
    delivery checked (module docstring); ``refused`` counts the deliveries dropped.

    ``wakeup_fd``: a descriptor that turns readable when a delivery is put in the inbox, so that a
    process that also waits on sockets (the vehicle: its MAVLink links) waits for both in one
    ``select`` instead of polling each in turn with short timeouts, which cost a real-time vehicle
    dozens of wake-ups per step. Its order: a delivery is put in the inbox, then a byte written,
    so that ``drain_wakeups`` followed by a look at the inbox misses nothing that came before it,
    and whatever comes after wakes the next ``select``."""

    def __init__(self, session: zenoh.Session, prefix: str, bus_key: bytes | None = None):
        self.session = session
        self.keys = Keys(prefix)
        self.bus_key = bus_key
        self.refused = 0
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._wake_r: int | None = None
        self._wake_w: int | None = None
        self._subs: dict[str, zenoh.Subscriber] = {}
        self._pubs: dict[str, zenoh.Publisher] = {}

    @classmethod
    def open_router(
        cls, port: int, prefix: str, creds=None, count: int = 0, listen: tuple[str, ...] = ("127.0.0.1",)
    ) -> Bus:
        """The swarm's router; with ``creds`` (the arbiter's ``sitl.credentials.Credentials``) a
        closed one: the members' dictionary is written to a private file only for the open. The
        routers of other hosts (``creds.swarm["links"]``, ``sitl.hosts``) connect on the addresses
        of ``listen`` beyond loopback."""
        try:
            if creds is None:
                return cls(zenoh.open(router_config(port, listen=listen)), prefix)
            fd, path = tempfile.mkstemp(prefix="mavswarm-bus-", suffix=".txt")  # mode 0600
            try:
                with os.fdopen(fd, "w") as fh:
                    fh.write(creds.dictionary or "")
                swarm = creds.swarm or {}
                cfg = router_config(
                    port,
                    dictionary_file=path,
                    acl=swarm_acl(prefix, count, link_grants(prefix, swarm.get("links", {}), "usernames")),
                    user=creds.user,
                    password=creds.password,
                    listen=listen,
                    zid=swarm.get("zid"),
                )
                return cls(zenoh.open(cfg), prefix, creds.bus_key)
            finally:
                os.unlink(path)  # zenoh has read it: nothing of the swarm's credentials stays on disk
        except zenoh.ZError as exc:
            raise BusError(
                f"cannot open the zenoh router on tcp/{'+'.join(listen)}:{port}: {_first_line(exc)}"
            ) from None

    @classmethod
    def open_client(
        cls, port: int, prefix: str, creds=None, connect_timeout_s: float = CONNECT_TIMEOUT_S
    ) -> Bus:
        try:
            user, password, key = (
                (creds.user, creds.password, creds.bus_key) if creds is not None else (None, None, None)
            )
            return cls(
                zenoh.open(
                    client_config(port, user=user, password=password, connect_timeout_s=connect_timeout_s)
                ),
                prefix,
                key,
            )
        except zenoh.ZError as exc:
            raise BusError(
                f"cannot reach the swarm's zenoh router on tcp/127.0.0.1:{port}"
                f"{' as ' + creds.user if creds is not None else ''}: {_first_line(exc)}"
            ) from None

    def _tag(self, key: str, payload: bytes) -> bytes:
        return hmac.digest(self.bus_key, key.encode() + b"\0" + payload, "sha256")[:TAG_BYTES]

    def wakeup_fd(self) -> int:
        """The read end of the wake-up pipe (class docstring); made on the first call, before any
        ``subscribe`` whose deliveries it must signal."""
        if self._wake_r is None:
            self._wake_r, self._wake_w = os.pipe()
            os.set_blocking(self._wake_r, False)
            os.set_blocking(self._wake_w, False)
        return self._wake_r

    def drain_wakeups(self) -> None:
        """Empty the wake-up pipe (then look at the inbox: class docstring)."""
        try:
            while os.read(self._wake_r, 4096):
                pass
        except BlockingIOError:
            pass

    def _deliver(self):
        """The inbox's put, followed by a wake-up byte when a pipe is in use. A full pipe already
        signals (its reader drains it and then looks at the inbox), so a write it refuses is none lost."""
        put, w = self.inbox.put, self._wake_w
        if w is None:
            return put

        def put_and_wake(item, put=put, w=w):
            put(item)
            try:
                os.write(w, b"\x01")
            except (BlockingIOError, OSError):
                pass

        return put_and_wake

    def subscribe(self, key: str) -> None:
        put = self._deliver()
        if self.bus_key is None:

            def cb(sample, put=put):
                put((str(sample.key_expr), sample.payload.to_bytes()))
        else:

            def cb(sample, put=put):
                k, b = str(sample.key_expr), sample.payload.to_bytes()
                if len(b) < TAG_BYTES or not hmac.compare_digest(
                    b[-TAG_BYTES:], self._tag(k, b[:-TAG_BYTES])
                ):
                    self.refused += 1
                    return
                put((k, b[:-TAG_BYTES]))

        self._subs[key] = self.session.declare_subscriber(key, cb)

    def unsubscribe(self, key: str) -> None:
        sub = self._subs.pop(key, None)
        if sub is not None:
            sub.undeclare()

    def declare(self, key: str) -> zenoh.Publisher:
        """The (reliable, blocking) publisher of ``key``; declare before the barrier so that the
        first step does not pay for it."""
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
            )
        return pub

    def publish(self, key: str, payload: bytes) -> None:
        if self.bus_key is not None:
            payload = payload + self._tag(key, payload)
        self.declare(key).put(payload)

    def get(self, timeout: float | None) -> tuple[str, bytes] | None:
        try:
            return (
                self.inbox.get(timeout=timeout) if timeout is None or timeout > 0 else self.inbox.get_nowait()
            )
        except queue.Empty:
            return None

    def close(self) -> None:
        try:
            for s in self._subs.values():
                s.undeclare()
            for p in self._pubs.values():
                p.undeclare()
            self.session.close()
        except Exception:  # noqa: BLE001 - closing after the peer went away must not fail the exit
            return  # the pipe stays open: a callback might still write to its (reused) number
        for fd in (self._wake_r, self._wake_w):
            if fd is not None:
                os.close(fd)
        self._wake_r = self._wake_w = None


# ---------------------------------------------------------------- ready barrier
def ready_payload(role: str, instance: int, pid: int) -> bytes:
    return f"{role}/{int(instance)}/{int(pid)}".encode()


def parse_ready(payload: bytes) -> tuple[str, int, int] | None:
    try:
        role, inst, pid = payload.decode().split("/")
        return role, int(inst), int(pid)
    except (ValueError, UnicodeDecodeError):
        return None


class ReadyAnnouncer:
    """Repeats a participant's ready message until the first message of the run arrives."""

    PERIOD_S = 0.2

    def __init__(self, bus: Bus, role: str, instance: int, pid: int):
        self.bus = bus
        self.key = bus.keys.ready_of(role, instance)
        self.payload = ready_payload(role, instance, pid)
        self.next_t = 0.0

    def tick(self) -> None:
        now = time.monotonic()
        if now >= self.next_t:
            self.bus.publish(self.key, self.payload)
            self.next_t = now + self.PERIOD_S
