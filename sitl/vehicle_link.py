"""The vehicle's MAVLink endpoint: its peers, per-link message rates, telemetry frames and the
answers a ground station expects (COMMAND_ACK, parameters, AUTOPILOT_VERSION, an empty mission).

Two UDP sockets on 127.0.0.1 (``sitl.mavlink_io.ports_for``): P + 10·I + 4 carries the link to
the vehicle's own autopilot and nothing else; P + 10·I carries the ground station's and the
external tools' links. Telemetry goes only to the configured peers (the autopilot, the ground
station, optional external tools), never to whoever sends something; a datagram from an address
that is no configured peer of that socket is counted and ignored. The ground-station peer
(P + 10·I + 2) is configured on every vehicle but gets telemetry only from the first valid frame
it sends (``mav-gs fly`` sends a HEARTBEAT at once), so a ground station can attach to a running
swarm and none costs nothing; the autopilot and explicit ``--peer`` addresses get it from the
start (MAVProxy's ``udpin`` waits to be spoken to first).
Each peer is a link of its own: its own sequence numbers, signing link id and message
intervals, so a ground station's SET_MESSAGE_INTERVAL or REQUEST_DATA_STREAM changes only its
own link. Steering and the tag are accepted only from the vehicle's own autopilot: its link's
address, system id I + 1, component MAV_COMP_ID_ONBOARD_COMPUTER and, with signing on, a good
signature (``sitl.vehicle`` applies them).

Signing: ``signing_key`` (the user's ``--signing-key``) covers the ground-station and external
links, so MAVProxy or QGroundControl work with the user's key. ``autopilot_key``, when given,
is the autopilot link's own key (made per swarm, never the user's): with it, a process that
takes over the autopilot's port after the autopilot died cannot steer, since its unsigned,
wrongly signed or replayed frames are refused and counted. Without it the autopilot link uses
``signing_key`` (or nothing).

Bounded work, whatever arrives (``poll``): datagrams over ``sitl.mavlink_io.DATAGRAM_LIMIT``
bytes are refused unparsed and parsing is linear (``parse_datagram``); each poll reads the
autopilot socket first, until it is empty (at most AUTOPILOT_POLL_DATAGRAMS), then the tools'
socket for at most TOOLS_POLL_DATAGRAMS datagrams or TOOLS_POLL_S seconds, leaving the rest in
the kernel's buffer for the next poll, so no ground station or tool traffic makes the
autopilot's command wait for more than one such budget. Answers to requests are rate-limited
per peer (``sitl.vehicle_peers.AnswerBudget``). Commands whose fields are non-finite or out of
range are refused and counted (``bad_commands``), never applied.

Its parts: ``sitl.vehicle_peers`` (a peer's link, its answer budget, the counters, the sockets),
``sitl.vehicle_telemetry`` (what each message reports, at which default rate in simulated steps)
and ``sitl.vehicle_requests`` (the answers to requests). This module owns the sockets' reading
and sending: which peer gets what, and which frames are accepted, refused or answered.
"""

from __future__ import annotations

import math
import socket
import time

import pymavlink.dialects.v20.common as mavdef

from sitl.mavlink_io import (
    AUTOPILOT_COMPID,
    DATAGRAM_LIMIT,
    MAX_BODY_YAW_RATE_RAD_S,
    MSGS,
    MSGS_BY_ID,
    VEHICLE_COMPID,
    Encoder,
    Frame,
    ParseCounters,
    SignatureChecker,
    Signer,
    pack_datagrams,
    pack_payload,
    parse_datagram,
    unpack_payload,
)
from sitl.params import MAX_STEPS
from sitl.vehicle_peers import LinkCounters, Peer, udp_socket
from sitl.vehicle_requests import (
    ANSWERED,
    COMMAND_PARAMS_READ,
    command_result,
    data_stream,
    ftp_nak,
    param_value,
    vehicle_params,
)
from sitl.vehicle_telemetry import (
    AUTOPILOT_RATES,
    GS_RATES,
    STATUS_MSGS,
    TELEMETRY_MSGS,
    Snapshot,
    telemetry_payloads,
)

# Poll budgets (see the module docstring). The autopilot sends one datagram a step (two with a
# tag, a few more on repeats), so its budget only guards against a squatter on its port: 16
# datagrams of at most DATAGRAM_LIMIT bytes parse in under 30 ms even when crafted (~1.7 ms
# each). The tools' budget keeps a flood from holding a poll: a ground station sends a few
# datagrams a step.
AUTOPILOT_POLL_DATAGRAMS = 16
TOOLS_POLL_DATAGRAMS = 32
TOOLS_POLL_S = 0.002  # wall-clock s of tools' traffic per poll


class VehicleLink:
    """The vehicle's sockets and links. ``poll`` reads what has arrived and answers requests
    itself; steering and tag frames of the own autopilot are returned to the caller.

    ``bind_port``: the tools' socket (P + 10·I); ``autopilot_bind_port``: the autopilot link's
    socket (P + 10·I + 4). ``peers``: (name, address) pairs; the one named "autopilot" is served
    on the autopilot socket, the others on the tools' socket. ``gs_from_start``: the "gs" peer
    gets telemetry from the start, like the others (the swarm's own recorder)."""

    def __init__(
        self,
        instance: int,
        bind_port: int,
        peers: list[tuple[str, tuple[str, int]]],
        signing_key: bytes | None,
        command_timeout_s: float,
        *,
        autopilot_bind_port: int,
        autopilot_key: bytes | None = None,
        gs_from_start: bool = False,
    ):
        self.instance = instance
        self.sysid = instance + 1
        self.sock = udp_socket(bind_port)
        self.autopilot_sock = udp_socket(autopilot_bind_port)
        self.sockets = [self.autopilot_sock, self.sock]  # for select(): a poll reads both
        self.parse = ParseCounters()
        self.counters = LinkCounters()
        self.checker = SignatureChecker(signing_key) if signing_key else None
        ap_key = autopilot_key or signing_key
        self.autopilot_checker = SignatureChecker(ap_key) if ap_key else None
        self.peers: list[Peer] = []
        self.by_addr: dict[tuple[str, int], Peer] = {}  # tools' socket
        self.autopilot_by_addr: dict[tuple[str, int], Peer] = {}  # autopilot socket
        for link_id, (name, addr) in enumerate(peers):
            addr = (socket.gethostbyname(addr[0]), int(addr[1]))
            own = name == "autopilot"
            key = ap_key if own else signing_key
            signer = Signer(key, link_id) if key else None
            defaults = AUTOPILOT_RATES if own else GS_RATES
            p = Peer(
                name,
                addr,
                Encoder(self.sysid, VEHICLE_COMPID, signer),
                dict(defaults),
                defaults,
                self.autopilot_sock if own else self.sock,
                active=name != "gs" or gs_from_start,
            )
            self.peers.append(p)
            (self.autopilot_by_addr if own else self.by_addr)[addr] = p
        self.params = vehicle_params(instance, command_timeout_s)

    def close(self) -> None:
        for s in self.sockets:
            s.close()

    # ------------------------------------------------------------ sending
    def send(self, peer: Peer, frames: list[bytes]) -> None:
        for dg in pack_datagrams(frames):
            try:
                peer.sock.sendto(dg, peer.addr)
            except OSError:  # a peer that is gone (ICMP unreachable) must not stop the vehicle
                pass

    def telemetry(
        self,
        snap: Snapshot,
        *,
        flying: bool,
        force_position: bool = False,
        prestart: bool = False,
        only: Peer | None = None,
        autopilot_snap: Snapshot | None = None,
    ) -> None:
        """State k's telemetry to every peer, by that peer's rates. Ended flights send only the
        status messages; ``force_position`` sends the position set once regardless of rates.
        ``prestart``: the once-a-second telemetry before step 0, for tools only (the autopilot
        must see state 0 only when step 0 has begun). ``autopilot_snap``: what the autopilot's
        link is sent instead (the link impairments' view, ``sitl.link_loss``)."""
        payloads = {}
        for peer in self.peers if only is None else [only]:
            if not peer.active or (prestart and peer.name == "autopilot"):
                continue
            if autopilot_snap is not None and autopilot_snap is not snap and peer.name == "autopilot":
                self.telemetry(autopilot_snap, flying=flying, force_position=force_position, only=peer)
                continue
            frames = []
            for name in TELEMETRY_MSGS:
                n = peer.rates.get(name, 0)
                due = n > 0 and snap.k % n == 0
                if name not in STATUS_MSGS:
                    if not flying and not force_position:
                        continue
                    if force_position and name in peer.defaults:
                        due = True
                if not due:
                    continue
                if name not in payloads:
                    payloads[name] = telemetry_payloads(name, snap)
                d = MSGS[name]
                frames.extend(peer.encoder.frame_payload(d, pl) for pl in payloads[name])
            if frames:
                self.send(peer, frames)

    def heartbeat(self, snap: Snapshot) -> None:
        """A HEARTBEAT to every active peer now (on a change of system status)."""
        d = MSGS["HEARTBEAT"]
        (pl,) = telemetry_payloads("HEARTBEAT", snap)
        for peer in self.peers:
            if peer.active:
                self.send(peer, [peer.encoder.frame_payload(d, pl)])

    def statustext(self, severity: int, text: str) -> None:
        d = MSGS["STATUSTEXT"]
        pl = pack_payload(d, {"severity": severity, "text": text[:50]})
        for peer in self.peers:
            self.send(peer, [peer.encoder.frame_payload(d, pl)])

    # ------------------------------------------------------------ receiving
    def poll(self, snap: Snapshot | None) -> list[tuple[str, dict, Frame]]:
        """Read what has arrived, within the budgets of the module docstring: the autopilot
        socket first, then the tools' socket; answer requests; return the own autopilot's
        SET_ATTITUDE_TARGET and DO_FLIGHTTERMINATION frames as (name, fields, frame)."""
        out: list[tuple[str, dict, Frame]] = []
        self._read(
            self.autopilot_sock,
            self.autopilot_by_addr,
            self.autopilot_checker,
            AUTOPILOT_POLL_DATAGRAMS,
            None,
            snap,
            out,
        )
        self._read(self.sock, self.by_addr, self.checker, TOOLS_POLL_DATAGRAMS, TOOLS_POLL_S, snap, out)
        return out

    def _read(
        self,
        sock,
        peers: dict,
        checker: SignatureChecker | None,
        max_datagrams: int,
        max_s: float | None,
        snap: Snapshot | None,
        out: list,
    ) -> None:
        t_end = time.perf_counter() + max_s if max_s is not None else None
        for _ in range(max_datagrams):
            try:
                # One byte over the limit is enough to tell an oversize datagram (the kernel drops
                # the rest of it), which parse_datagram then refuses unparsed.
                data, addr = sock.recvfrom(DATAGRAM_LIMIT + 1)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue  # e.g. ECONNREFUSED left over from an ICMP error: nothing was lost
            peer = peers.get(addr)
            if peer is None:
                self.counters.unknown_peer += 1
            else:
                for fr in parse_datagram(data, self.parse):
                    if checker is not None:
                        verdict = checker.check(fr.raw, fr.sysid, fr.compid)
                        if verdict != "ok":
                            setattr(self.counters, verdict, getattr(self.counters, verdict) + 1)
                            self.counters.autopilot_link_refused += checker is self.autopilot_checker
                            continue
                    peer.active = True
                    r = self._handle(peer, fr, snap)
                    if r is not None:
                        out.append(r)
            if t_end is not None and time.perf_counter() >= t_end:
                break
        self.counters.poll_budget_stops += 1

    def is_own_autopilot(self, peer: Peer, fr: Frame) -> bool:
        return peer.name == "autopilot" and fr.sysid == self.sysid and fr.compid == AUTOPILOT_COMPID

    def _refuse(self, peer: Peer, fr: Frame, cmd: int | None = None) -> None:
        """A command with a non-finite or out-of-range field: counted, never applied; a
        COMMAND_LONG is answered MAV_RESULT_DENIED ("invalid parameters, do not retry"), within
        the peer's answer budget."""
        self.counters.bad_commands += 1
        if cmd is not None and self._may_answer(peer):
            self._answer(peer, [self._ack_frame(peer, fr, cmd, mavdef.MAV_RESULT_DENIED)])

    def _may_answer(self, peer: Peer) -> bool:
        if peer.answers.allow(time.monotonic()):
            return True
        self.counters.rate_limited += 1
        return False

    def _handle(self, peer: Peer, fr: Frame, snap: Snapshot | None):
        d = MSGS_BY_ID[fr.msgid]
        name = d.name
        if name == "HEARTBEAT":
            return None
        f = unpack_payload(d, fr.payload)
        if name == "SET_ATTITUDE_TARGET":
            if not (self.is_own_autopilot(peer, fr) and f["target_system"] == self.sysid):
                self.counters.foreign_commands += 1
                return None
            if not abs(f["body_yaw_rate"]) <= MAX_BODY_YAW_RATE_RAD_S:  # also False for NaN
                self._refuse(peer, fr)
                return None
            return name, f, fr
        if f.get("target_system", 0) not in (0, self.sysid) or name not in ANSWERED:
            return None
        if name == "COMMAND_LONG":
            cmd = f["command"]
            if not all(math.isfinite(f[p]) for p in COMMAND_PARAMS_READ.get(cmd, ())):
                self._refuse(peer, fr, cmd)
                return None
            if cmd == mavdef.MAV_CMD_DO_FLIGHTTERMINATION:
                if not self.is_own_autopilot(peer, fr):
                    self.counters.foreign_commands += 1  # answered DENIED below
                elif not 0.0 <= f["param2"] <= MAX_STEPS:  # param2 names the step
                    self._refuse(peer, fr, cmd)
                    return None
                else:
                    return name, f, fr  # the vehicle acks it (it knows the step)
        if self._may_answer(peer):
            self._answer(peer, self._answer_frames(peer, fr, name, f, snap))
        return None

    def _answer_frames(self, peer: Peer, fr: Frame, name: str, f: dict, snap: Snapshot | None) -> list[bytes]:
        """The frames that answer request ``name`` of ``peer`` (possibly none)."""
        if name == "COMMAND_LONG":
            cmd = f["command"]
            if cmd == mavdef.MAV_CMD_DO_FLIGHTTERMINATION:  # not from the own autopilot
                return [self._ack_frame(peer, fr, cmd, mavdef.MAV_RESULT_DENIED)]
            extra: list[bytes] = []
            result = command_result(peer, self.sysid, cmd, f, snap, extra)
            return extra + [self._ack_frame(peer, fr, cmd, result)]
        if name == "REQUEST_DATA_STREAM":
            data_stream(peer, f["req_stream_id"], f["req_message_rate"], f["start_stop"])
            return []
        if name == "PARAM_REQUEST_LIST":
            return [param_value(peer, self.params, i) for i in range(len(self.params))]
        if name in ("PARAM_REQUEST_READ", "PARAM_SET"):
            pid = f["param_id"].decode("ascii", "replace")
            idx = next((i for i, (n, _) in enumerate(self.params) if n == pid), -1)
            if name == "PARAM_REQUEST_READ" and idx < 0 and 0 <= f["param_index"] < len(self.params):
                idx = f["param_index"]
            # PARAM_SET: the parameters are read-only; the answer gives the value kept.
            return [param_value(peer, self.params, idx)] if idx >= 0 else []
        if name == "FILE_TRANSFER_PROTOCOL":
            return [ftp_nak(peer, fr, bytes(f["payload"]))]
        if name == "MISSION_REQUEST_LIST":
            return [
                peer.encoder.encode(
                    "MISSION_COUNT",
                    count=0,
                    target_system=fr.sysid,
                    target_component=fr.compid,
                    mission_type=f["mission_type"],
                )
            ]
        return []

    def _answer(self, peer: Peer, frames: list[bytes]) -> None:
        peer.answers.tokens -= len(frames)
        self.send(peer, frames)

    def ack(self, peer: Peer, fr: Frame, command: int, result: int, result_param2: int = 0) -> None:
        """COMMAND_ACK of the own autopilot's commands (``sitl.vehicle``): not rate-limited, since
        the autopilot's link carries one command a step."""
        self.send(peer, [self._ack_frame(peer, fr, command, result, result_param2)])

    def _ack_frame(self, peer: Peer, fr: Frame, command: int, result: int, result_param2: int = 0) -> bytes:
        self.counters.acks_sent += 1
        return peer.encoder.encode(
            "COMMAND_ACK",
            command=command,
            result=result,
            progress=0,
            result_param2=result_param2,
            target_system=fr.sysid,
            target_component=fr.compid,
        )

    def stats(self) -> dict:
        return {**self.parse.as_dict(), **self.counters.as_dict()}
