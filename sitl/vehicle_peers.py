"""The vehicle's links, one per peer: the peer's address, socket, encoder (its own sequence
numbers and signing link id), message intervals and answer budget (``Peer``), the token bucket
that rate-limits answers to requests (``AnswerBudget``), the link's counters (``LinkCounters``)
and the vehicle's UDP sockets on 127.0.0.1 (``udp_socket``). ``sitl.vehicle_link`` drives them.
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass, field

from sitl.mavlink_io import Encoder

# Answers per peer: a token bucket of answer frames over wall time (it protects the process's CPU
# and the loopback, not the simulation, so it runs on the wall clock even in lockstep). Answering
# costs ~35 us for COMMAND_ACK + AUTOPILOT_VERSION against ~14 us to parse and drop a request, and
# a ground station that waits for each answer asks as fast as the vehicle answers (hundreds a
# second in lockstep; tests/test_swarm_wire.py's tool does). 1,000 frames at once and 500 a second
# serve such a client and a connecting ground station (~40 frames: 9 PARAM_VALUE, the version,
# mission counts, an FTP NAK, message-interval acks) in full, and hold a flood of requests
# (the 50,000 a second, 100,000 answer frames) to 500 frames a second per peer: under 1 %
# of a core.
ANSWER_BURST_FRAMES = 1000.0
ANSWER_FRAMES_PER_S = 500.0


@dataclass
class AnswerBudget:
    """One peer's token bucket of answer frames (wall clock). A request is answered while the
    bucket holds at least one frame; its answer's frames are then taken, even if that leaves the
    bucket below zero (an answer is never cut short), so over any interval T a peer gets at most
    ANSWER_BURST_FRAMES + ANSWER_FRAMES_PER_S·T frames plus one answer (<= 9 frames)."""

    tokens: float = ANSWER_BURST_FRAMES
    stamp: float = field(default_factory=time.monotonic)

    def allow(self, now: float) -> bool:
        self.tokens = min(ANSWER_BURST_FRAMES, self.tokens + (now - self.stamp) * ANSWER_FRAMES_PER_S)
        self.stamp = now
        return self.tokens >= 1.0


@dataclass
class Peer:
    name: str
    addr: tuple[str, int]
    encoder: Encoder
    rates: dict  # message name -> interval in steps (0 = off)
    defaults: dict
    sock: socket.socket  # the vehicle's socket this link uses
    active: bool = True  # telemetry flows; the ground-station peer waits until it is heard from
    answers: AnswerBudget = field(default_factory=AnswerBudget)


@dataclass
class LinkCounters:
    unknown_peer: int = 0  # datagrams from addresses that are no configured peer
    unsigned: int = 0  # refused: unsigned frame while signing is on
    bad_signature: int = 0  # refused: wrong signature
    replay: int = 0  # refused: timestamp not newer than the stream's last
    foreign_commands: int = 0  # steering/tag frames not from the own autopilot (ignored)
    stale_commands: int = 0  # commands for a step that is not the one awaited (repeats)
    resent: int = 0  # lockstep telemetry sent again to the autopilot (no command yet)
    acks_sent: int = 0
    bad_commands: int = 0  # refused: a command field non-finite or out of range
    rate_limited: int = 0  # requests left unanswered: the peer's answer budget was spent
    poll_budget_stops: int = 0  # socket reads that stopped on a poll budget (datagrams may be left)
    autopilot_link_refused: int = 0  # of unsigned + bad_signature + replay: on the autopilot's link

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def udp_socket(port: int) -> socket.socket:
    """A non-blocking UDP socket bound to 127.0.0.1:``port`` with a 1 MiB receive buffer."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    s.bind(("127.0.0.1", port))
    s.setblocking(False)
    return s
