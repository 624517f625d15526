"""``mav-sitl``: one simulated MAV per process, behind a MAVLink 2 endpoint on 127.0.0.1.

The vehicle steps its own airframe and sensors with the world model's functions
(``sitl.world.sonar_ranges_cm`` for phase 1, ``sitl.world.fly_own`` for phases 2-3: move,
energy, its own deaths at the map edge, a building or an empty battery) and nothing else: the
phases that span vehicles are the target process's (``sitl.arbiter``). Its flags: ``sitl.vehicle_cli``.

One step k, lockstep (the default):
 1. the arbiter publishes state k on zenoh (every MAV's true position and end reason, the
    target's true position); the vehicle takes its teammates' positions and the target from it;
 2. it senses (sonar in whole cm) and sends its telemetry of state k to every peer: to its
    autopilot GLOBAL_POSITION_INT and three DISTANCE_SENSOR (time_boot_ms = step k's simulated
    time), to the ground station the full set at that link's rates;
 3. it waits for its autopilot's command for step k: SET_ATTITUDE_TARGET whose time_boot_ms
    names step k (body_yaw_rate, float32 rad/s, turned back into the step's turn with
    ``maps.wire.yaw_rate_to_turn``), preceded when the tag fires by COMMAND_LONG
    MAV_CMD_DO_FLIGHTTERMINATION (param1 = 1, param2 = k), which it acknowledges with
    COMMAND_ACK (result_param2 = k). A repeat of either for a step already taken changes nothing;
    with no command 0.25 s after its telemetry the vehicle sends that telemetry again (a lost
    datagram), and the autopilot answers a repeat with its command for that step again;
 4. it applies phases 2-3 and publishes its move for step k on zenoh; the arbiter resolves the
    step and publishes state k + 1.

Failsafe (documented behaviour when the autopilot goes silent): if no command for the awaited
step arrives within ``--command-timeout`` seconds of wall time (lockstep), or for that long in a
row (real time), the vehicle announces "failsafe" (STATUSTEXT, HEARTBEAT system_status
MAV_STATE_CRITICAL) and loiters: it turns clockwise at the maximum turn rate every step, never
tags, and keeps flying until its battery or the world ends the flight. In lockstep it stops
waiting for commands; a command for the current step that has arrived by then clears it.

Real time (``--realtime``): the arbiter paces the steps; a command that is not there
0.6 step periods after state k arrived is late, and the vehicle holds the last one (the last
yaw rate, never a repeated tag) and reports the step as late.

Link impairments (``sitl.link_loss``, the ``--*-link-*`` flags): the vehicle applies both
directions of its autopilot link's loss and delay, since the autopilot never imports the world's
rules. It sends its autopilot, as step k's telemetry, the sensor reading the impaired link has
delivered by step k, and applies the command that has arrived by step k; the datagrams themselves
all travel, so the lockstep above is unchanged.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import select
import sys
import time

import numpy as np
import pymavlink.dialects.v20.common as mavdef

from maps.wire import yaw_rate_to_turn
from sitl.bus import Bus, ReadyAnnouncer
from sitl.bus_messages import MOVE_FAILSAFE, MOVE_LATE, MOVE_TAG, MoveMsg, StateMsg
from sitl.credentials import read_secrets_fd
from sitl.geometry import build_grid
from sitl.grid_file import load_grid
from sitl.link_loss import LinkShim, command_link_on, command_source, sensor_link_on, sensor_source
from sitl.mavlink_io import (
    is_loopback,
    load_signing_key,
    parse_hostport,
    ports_for,
    step_time_ms,
    step_time_us,
    zenoh_port_for,
)
from sitl.params import END_REASON_NAMES, FLYING, MAX_TURN_RAD, STEP_S, TAG
from sitl.proc import UsageError, die_with_parent, process_start_s, run_main
from sitl.scenario import default_starts
from sitl.scenario_args import world_from_args
from sitl.sensors import impaired
from sitl.settings import WorldSettings
from sitl.state import episode_state
from sitl.vehicle_cli import build_parser
from sitl.vehicle_kernels import fly, sense
from sitl.vehicle_link import Snapshot, VehicleLink
from sitl.world import initial_state

REALTIME_COMMAND_FRACTION = 0.6  # of a step period: the autopilot's budget in real time
PRESTART_HEARTBEAT_S = 1.0
RESEND_S = 0.25  # lockstep: no command this long after the telemetry: send the step's telemetry again
ARBITER_CHECK_S = 0.5  # between steps: how often the vehicle looks whether the target process is silent
INBOX_FIRST_S = 0.005  # between steps: waited on the bus's inbox alone before the links join the wait


def warm_kernels(grid, n: int, i: int = 0) -> None:
    """Load (or compile and cache) every kernel a vehicle's step calls, with the argument types
    the step uses, on a scratch record: before the barrier, and from ``mav-swarm warm``."""
    es = episode_state(n)
    initial_state(es, np.zeros((n, 3)), 0.0, 0.0)
    rules, seed = WorldSettings().rules(), np.uint64(0)  # every WorldRules has the same numba type
    lat0, lon0 = grid.origin_lat_deg, grid.origin_lon_deg
    sense(grid, rules, seed, 0, i, es, lat0, lon0, True)
    fly(grid, rules, seed, 0, i, es, 0.0, lat0, lon0)
    yaw_rate_to_turn(0.0)
    sensor_source(rules, seed, 1, i)
    command_source(rules, seed, 1, i)


class Vehicle:
    def __init__(self, args: argparse.Namespace):
        if args.count < 1 or not 0 <= args.instance < args.count:
            raise UsageError(f"--instance must be in [0, --count), got {args.instance} of {args.count}")
        self.args = args
        self.i = i = args.instance
        self.n = n = args.count
        self.world = world_from_args(args)
        self.rules = self.world.rules()
        if impaired(self.rules) and (args.seed is None or args.seed < 0):
            raise UsageError(
                "--seed: the sensor impairments (--gps-noise-m, ...) draw from the episode's seed"
            )
        lossy = self.rules.sensor_link_loss_p > 0.0 or self.rules.command_link_loss_p > 0.0
        if lossy and (args.seed is None or args.seed < 0):
            raise UsageError(
                "--seed: the link losses (--sensor-link-loss-p, ...) draw from the episode's seed"
            )
        self.seed = np.uint64(args.seed or 0)
        map_data = self.world.map_data
        self.grid = load_grid(args.grid, map_data) if args.grid else build_grid(map_data)
        self.lat0, self.lon0 = self.grid.origin_lat_deg, self.grid.origin_lon_deg
        # The episode's state (sitl.state) as this vehicle sees it: its own MAV's row is its own,
        # the others' positions and the target come with each state message (for the sonar).
        # State 0 of every MAV; the target is not known before state 0 arrives.
        self.es = es = episode_state(n)
        initial_state(es, default_starts(map_data, n), 0.0, 0.0)
        self.x, self.y, self.heading, self.energy = es.x_m, es.y_m, es.heading_rad, es.energy
        self.reason, self.end_step = es.reason, es.end_step
        self.my_x, self.my_y = self.x[i], self.y[i]

        ports = ports_for(args.base_port, i)
        peers = [("autopilot", self._addr(args.autopilot, ports.autopilot, args))]
        if (args.gs or "").lower() != "none":
            peers.append(("gs", self._addr(args.gs, ports.gs, args)))
        for k, text in enumerate(args.peer):
            peers.append((f"peer{k}", self._addr(text, None, args)))
        key = None
        if args.signing_key:
            try:
                key = load_signing_key(args.signing_key)
            except (OSError, ValueError) as exc:
                raise UsageError(f"--signing-key: {exc}") from None
        self.creds = read_secrets_fd(args.secrets_fd) if args.secrets_fd is not None else None
        self.link = VehicleLink(
            i,
            ports.vehicle,
            peers,
            key,
            args.command_timeout,
            autopilot_key=self.creds.link_key if self.creds else None,
            autopilot_bind_port=ports.vehicle_onboard,
            gs_from_start=args.gs_from_start,
        )
        self.autopilot_peer = self.link.peers[0]
        self.bus = Bus.open_client(args.zenoh_port or zenoh_port_for(args.base_port), args.prefix, self.creds)
        self.refused = 0  # state messages dropped by StateMsg.check
        # Between steps the vehicle waits for the next state and its links' datagrams in one select
        # (sitl.bus.Bus.wakeup_fd): no polling, so a real-time vehicle sleeps until something comes.
        self.wait_fds = [self.bus.wakeup_fd(), *self.link.sockets]
        self.bus.subscribe(self.bus.keys.state)
        self.bus.declare(self.bus.keys.move(i))
        # The link impairments (sitl.link_loss), applied at this end of the autopilot's link.
        on = sensor_link_on(self.rules) or command_link_on(self.rules)
        self.shim = LinkShim(self.rules, int(self.seed), i) if on else None
        self.realtime = bool(args.realtime)
        self.period_s = STEP_S / max(args.speedup, 1e-9)
        self.last_yaw_rate = 0.0
        self.last_turn = 0.0
        self.failsafe = False
        self.failsafe_step = -1
        self.last_command_wall = time.monotonic()
        self.late_steps = 0
        self.tag_step = -1
        self.k = 0
        self.next_k = 0
        self.ended_reported = False
        self.phase_s = {"wait_state": 0.0, "sense_send": 0.0, "wait_command": 0.0, "fly_publish": 0.0}

    @staticmethod
    def _addr(text, default_port, args):
        if text is None:
            return ("127.0.0.1", default_port)
        try:
            host, port = parse_hostport(text)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        if not is_loopback(host):  # the socket is bound to 127.0.0.1: only loopback peers can be reached
            raise UsageError(f"peer {text} is not on 127.0.0.1 (the swarm runs on loopback only)")
        return (host, port)

    # ------------------------------------------------------------ telemetry
    def snapshot(self, k: int, sensed: tuple | None = None) -> Snapshot:
        """State k's telemetry; ``sensed``: what ``sense`` returned for it with the sonar (a
        flying step), else the position and heading are sensed here and the ranges read 3001."""
        i = self.i
        if sensed is None:
            sensed = sense(self.grid, self.rules, self.seed, k, i, self.es, self.lat0, self.lon0, False)
        r0, r1, r2, lat, lon, hdg = sensed
        if self.reason[i] != FLYING:
            status = mavdef.MAV_STATE_FLIGHT_TERMINATION
        elif self.failsafe:
            status = mavdef.MAV_STATE_CRITICAL
        else:
            status = mavdef.MAV_STATE_ACTIVE
        return Snapshot(
            k=k,
            time_boot_ms=step_time_ms(k),
            time_usec=step_time_us(k),
            lat_e7=int(lat),
            lon_e7=int(lon),
            hdg_cdeg=int(hdg),
            heading_rad=float(self.heading[i]),
            yaw_rate_rad_s=self.last_turn / STEP_S,
            energy=float(self.energy[i]),
            ranges_cm=(int(r0), int(r1), int(r2)),
            system_status=status,
            errors_comm=self.link.parse.bad_crc,
        )

    def warm_up(self) -> None:
        warm_kernels(self.grid, self.n, self.i)

    # ------------------------------------------------------------ the run
    def run(self) -> int:
        self.warm_up()
        print(f"mav-sitl {self.i}: ready {process_start_s():.2f} s after start", file=sys.stderr, flush=True)
        announcer = ReadyAnnouncer(self.bus, "vehicle", self.i, os.getpid())
        snap0 = self.snapshot(0)
        snap0.system_status = mavdef.MAV_STATE_STANDBY
        next_hb = 0.0
        state = None
        give_up = time.monotonic() + self.args.start_timeout
        while state is None:  # before step 0: answer tools, announce ready, wait for state 0
            if time.monotonic() > give_up:
                print(
                    f"mav-sitl {self.i}: the episode has not begun after {self.args.start_timeout:g} s; stopping",
                    file=sys.stderr,
                )
                return 3
            announcer.tick()
            now = time.monotonic()
            if now >= next_hb:
                self.link.telemetry(snap0, flying=True, prestart=True)
                next_hb = now + PRESTART_HEARTBEAT_S
            state = self._await_state(min(next_hb, announcer.next_t) - time.monotonic(), snap0)
        silent_since = time.monotonic()
        while True:
            if state is None:
                if time.monotonic() - silent_since > self.args.arbiter_timeout:
                    print(f"mav-sitl {self.i}: the target process is silent; stopping", file=sys.stderr)
                    return 3
                state = self._await_state(ARBITER_CHECK_S, None)
                continue
            silent_since = time.monotonic()
            if not self.step(state):
                break
            t0 = time.perf_counter()
            state = self._await_state(ARBITER_CHECK_S, None)
            self.phase_s["wait_state"] += time.perf_counter() - t0
        self._report()
        return 0

    def _await_state(self, timeout_s: float, snap: Snapshot | None) -> StateMsg | None:
        """The next state, within ``timeout_s`` (None if none came), answering the links'
        datagrams as they arrive (``snap``: the telemetry a request is answered from). First on
        the inbox alone for INBOX_FIRST_S (a lockstep state comes sooner, and the inbox wakes its
        waiter faster than a pipe does), then in one select on the bus's wake-up pipe and both
        sockets: woken by what comes, never by a timer (a real-time step is 147 ms long)."""
        deadline = time.monotonic() + max(timeout_s, 0.0)
        state = self._next_state(min(INBOX_FIRST_S, max(timeout_s, 0.0)))
        if state is not None:
            return state
        while True:
            self.bus.drain_wakeups()  # then the inbox (sitl.bus.Bus: nothing is missed)
            state = self._next_state(0)
            if state is not None:
                return state
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            try:
                ready, _, _ = select.select(self.wait_fds, [], [], left)
            except InterruptedError:
                continue
            if any(fd is not self.wait_fds[0] for fd in ready):
                self.link.poll(snap)

    def _next_state(self, timeout: float) -> StateMsg | None:
        """The next state (k = the one after the last), checked; anything else is dropped and
        counted, a repeat of an earlier state silently."""
        item = self.bus.get(timeout)
        while item is not None:
            msg = StateMsg.unpack(item[1])
            problem = "not a state message" if msg is None else msg.check(self.n, self.next_k)
            if problem is None:
                self.next_k = msg.k + 1
                return msg
            if msg is None or msg.k >= self.next_k:
                self.refused += 1
                if self.refused <= 10:
                    print(f"mav-sitl {self.i}: refused a state message: {problem}", file=sys.stderr)
            item = self.bus.get(0)
        return None

    def step(self, st: StateMsg) -> bool:
        """Handle state k; False once the episode is over."""
        i, k = self.i, st.k
        self.k = k
        if self.reason[i] == FLYING and st.reason[i] != FLYING:  # collision, tag or lost (the arbiter's)
            self.reason[i] = st.reason[i]
            self.end_step[i] = st.end_step[i]
        if self.reason[i] != FLYING:
            first = not self.ended_reported
            if first:  # the state where the flight ended: its position once more, and the event
                self._announce_end()
            self.link.telemetry(self.snapshot(k), flying=False, force_position=first)
            self.link.poll(None)
            return not st.over
        if st.over:
            self.link.telemetry(self.snapshot(k), flying=True, force_position=True)
            return False
        # Phase 1: sense, from state k.
        t0 = time.perf_counter()
        self.link.poll(None)  # a peer heard from before state k gets state k's telemetry
        self.x[:] = st.x_m
        self.y[:] = st.y_m
        self.x[i], self.y[i] = self.my_x, self.my_y
        np.equal(st.reason, FLYING, out=self.es.flying)
        self.es.target_m[0], self.es.target_m[1] = st.tx_m, st.ty_m
        sensed = sense(self.grid, self.rules, self.seed, k, i, self.es, self.lat0, self.lon0, True)
        snap = self.snapshot(k, sensed)
        ranges = snap.ranges_cm
        ap_snap = snap if self.shim is None else self._autopilot_view(k, snap)
        t_state = time.monotonic()
        self.link.telemetry(snap, flying=True, autopilot_snap=ap_snap)
        t1 = time.perf_counter()
        # Decide: the autopilot's command for step k.
        yaw_rate, tag, flags = self._await_command(k, snap, t_state, ap_snap)
        if self.shim is not None:  # the command that has arrived by step k (sitl.link_loss)
            arrived = not (flags & MOVE_LATE or self.failsafe)
            yaw_rate, tag = self.shim.command(k, (yaw_rate, tag) if arrived else None)
        t2 = time.perf_counter()
        if self.failsafe:
            turn, tag = MAX_TURN_RAD, False
            flags |= MOVE_FAILSAFE
        else:
            turn = float(yaw_rate_to_turn(yaw_rate))
        # Phases 2-3.
        # ... and the GPS fix of state k + 1, which the arbiter broadcasts to the teammates' autopilots.
        lat, lon = fly(self.grid, self.rules, self.seed, k, i, self.es, turn, self.lat0, self.lon0)
        self.my_x, self.my_y = self.x[i], self.y[i]
        self.last_turn = turn
        if tag:
            flags |= MOVE_TAG
        mv = MoveMsg(
            k,
            i,
            float(self.x[i]),
            float(self.y[i]),
            float(self.heading[i]),
            float(self.energy[i]),
            int(self.reason[i]),
            int(self.end_step[i]),
            flags,
            int(lat),
            int(lon),
            (int(ranges[0]), int(ranges[1]), int(ranges[2])),
            turn,
        )
        self.bus.publish(self.bus.keys.move(i), mv.pack())
        t3 = time.perf_counter()
        ph = self.phase_s
        ph["sense_send"] += t1 - t0
        ph["wait_command"] += t2 - t1
        ph["fly_publish"] += t3 - t2
        return True

    def _autopilot_view(self, k: int, snap: Snapshot) -> Snapshot:
        """Step k's telemetry for the autopilot: the sensor reading that the impaired link has
        delivered by step k (``LinkShim.reading``), in step k's frames."""
        held = self.shim.reading(k, snap)
        if held is snap:
            return snap
        return dataclasses.replace(
            snap,
            lat_e7=held.lat_e7,
            lon_e7=held.lon_e7,
            hdg_cdeg=held.hdg_cdeg,
            heading_rad=held.heading_rad,
            ranges_cm=held.ranges_cm,
        )

    def _announce_end(self) -> None:
        i = self.i
        self.ended_reported = True
        name = END_REASON_NAMES[int(self.reason[i])]
        sev = mavdef.MAV_SEVERITY_NOTICE if self.reason[i] == TAG else mavdef.MAV_SEVERITY_CRITICAL
        self.link.statustext(sev, f"MAV {i}: flight ended ({name}) at step {int(self.end_step[i])}")

    def _await_command(self, k: int, snap: Snapshot, t_state: float, ap_snap: Snapshot):
        """(yaw_rate, tag, flags) for step k, by the rules of the clock and the failsafe
        (``ap_snap``: the telemetry the autopilot was sent, repeated if no command comes)."""
        want_ms = step_time_ms(k)
        tag = self.tag_step == k
        timeout = self.args.command_timeout
        if self.realtime:
            deadline = t_state + REALTIME_COMMAND_FRACTION * self.period_s
        elif self.failsafe:
            deadline = t_state  # look once: a command already there clears the failsafe
        else:
            deadline = t_state + timeout
        resend_at = t_state + RESEND_S if not (self.realtime or self.failsafe) else float("inf")
        while True:
            for name, f, fr in self.link.poll(snap):
                if name == "COMMAND_LONG":
                    step = int(f["param2"])
                    if f["param1"] > 0.5 and step == k:
                        self.tag_step = k
                        tag = True
                        self.link.ack(self.autopilot_peer, fr, f["command"], mavdef.MAV_RESULT_ACCEPTED, k)
                    elif step == self.tag_step:
                        self.link.ack(self.autopilot_peer, fr, f["command"], mavdef.MAV_RESULT_ACCEPTED, step)
                    else:
                        self.link.counters.stale_commands += 1
                        self.link.ack(
                            self.autopilot_peer,
                            fr,
                            f["command"],
                            mavdef.MAV_RESULT_TEMPORARILY_REJECTED,
                            step,
                        )
                    continue
                if f["time_boot_ms"] != want_ms:  # a repeat for an earlier step, or not for this one
                    self.link.counters.stale_commands += 1
                    continue
                self.last_command_wall = time.monotonic()
                self.last_yaw_rate = f["body_yaw_rate"]
                if self.failsafe:
                    self.failsafe = False
                    self.link.statustext(
                        mavdef.MAV_SEVERITY_NOTICE, f"MAV {self.i}: failsafe cleared at step {k}"
                    )
                return self.last_yaw_rate, tag, 0
            now = time.monotonic()
            if now >= deadline:
                break
            if now >= resend_at:  # lockstep: the datagram may have been lost; a repeat is idempotent
                self.link.telemetry(ap_snap, flying=True, only=self.autopilot_peer)
                self.link.counters.resent += 1
                resend_at = now + RESEND_S
            try:
                select.select(self.link.sockets, [], [], min(deadline, resend_at) - now)
            except InterruptedError:
                pass
        # No command in time.
        if self.realtime:
            if not self.failsafe and time.monotonic() - self.last_command_wall >= timeout:
                self._engage_failsafe(k)
            self.late_steps += 1
            return self.last_yaw_rate, False, MOVE_LATE
        if not self.failsafe:
            self._engage_failsafe(k)
        return self.last_yaw_rate, False, 0

    def _engage_failsafe(self, k: int) -> None:
        self.failsafe = True
        self.failsafe_step = k
        self.link.statustext(
            mavdef.MAV_SEVERITY_WARNING, f"MAV {self.i}: failsafe at step {k}: autopilot silent"
        )
        self.link.heartbeat(self.snapshot(k))  # the status change at once, not at the next 1 Hz beat
        print(
            f"mav-sitl {self.i}: failsafe at step {k}: no command from the autopilot, loitering",
            file=sys.stderr,
        )

    def _report(self) -> None:
        stats = {
            "instance": self.i,
            "steps": self.k,
            "late_steps": self.late_steps,
            "failsafe_step": self.failsafe_step,
            "refused_bus": self.refused + self.bus.refused,
            **self.link.stats(),
            **({"link_" + k: v for k, v in self.shim.counts.items()} if self.shim else {}),
            "phase_s": {k: round(v, 3) for k, v in self.phase_s.items()},
        }
        print("mav-sitl stats " + json.dumps(stats), file=sys.stderr)

    def close(self) -> None:
        self.bus.close()
        self.link.close()


def main(argv: list[str] | None = None) -> int:
    def go() -> int:
        die_with_parent()
        args = build_parser().parse_args(argv)
        v = Vehicle(args)
        try:
            return v.run()
        finally:
            v.close()

    return run_main("mav-sitl", go)


if __name__ == "__main__":
    sys.exit(main())
