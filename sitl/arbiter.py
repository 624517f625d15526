"""The target process and step arbiter of a swarm (``python -m sitl.arbiter``, started by
``mav-swarm up``).

It hosts the swarm's zenoh router (``sitl.bus``), simulates the fixed target or the evader,
runs the lockstep barrier and resolves what spans vehicles with the world model's own
function for phases 4-6 (``sitl.world.resolve_step``: teammate collisions, tags and capture,
the evader's move), the one the batch world calls, in the phase order of ``docs/MODEL.md``.
Each vehicle process has already run phases 2-3 for itself (``fly_own``) and reports the
result. State 0, the end of flights still going and the trace are the world model's too
(``initial_state``, ``end_flights``, ``trace_arrays``/``trace_state``); the world keys come
whole as ``sitl.settings.WorldSettings`` from the scenario flags.

Step k:
  publish state k (true poses for the vehicles' sonar) and broadcast k (the target broadcast
  with every MAV's own broadcast position, degE7, for the autopilots) -> wait for the move of
  every vehicle flying at state k -> phases 4-6 -> state k + 1.
A vehicle whose move does not come within ``--lost-timeout`` seconds is declared ``lost`` at
step k (end_step = k: it flew k steps) and takes no further part; the swarm goes on.
In real time (``--realtime``) state k is published at t0 + k·STEP_S/speedup; a step is late
when a vehicle held its last command (its autopilot was late) or the step's moves came after
the next step was due.

With signals on (``world.signals`` >= 1) it also listens, read-only, to the autopilots' signals
(``<prefix>/signal/*``, ``sitl.signal_msg``): it never relays them (the autopilots hear one
another through the router, not through it), it only records each step's values into the trace's
``signal`` field and the step's trace row, so that the swarm's recordings show what was sent.
Before it publishes step k's row it waits for the step-k signal of every vehicle that moved in it
(``SIGNAL_WAIT_S`` at most, once per autopilot: a dead autopilot's signal reads 0).

After each step it publishes the step's trace row (``sitl.bus_messages.TraceRowMsg``) for a recorder. At
the end it writes the outcome (``sitl.outcome.outcome_dict`` with ``lost`` end reasons and
``late_steps``) and the per-step trace (.npz, the fields of ``evolve.evaluator.Trace`` for one
episode) where asked, and publishes both on ``<prefix>/final`` for a ground station. Interrupted
(SIGINT, SIGTERM) it does the same for the steps resolved so far, with ``"interrupted": {"step":
k, "by": signal}`` in the outcome, and exits 130 / 143.

Its flags are ``sitl.arbiter_cli``'s, its ready barrier ``sitl.arbiter_ready``'s.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import time

import numpy as np

from maps.files import atomic_write_bytes
from maps.wire import metres_to_e7
from sitl.arbiter_cli import build_parser
from sitl.arbiter_ready import wait_ready
from sitl.bus import Bus
from sitl.bus_messages import (
    MOVE_FAILSAFE,
    MOVE_LATE,
    MOVE_TAG,
    BroadcastMsg,
    MoveMsg,
    StateMsg,
    TraceRowMsg,
    pack_final,
)
from sitl.credentials import read_secrets_fd
from sitl.geometry import build_grid
from sitl.grid_file import load_grid
from sitl.mavlink_io import zenoh_port_for
from sitl.outcome import outcome_dict
from sitl.params import FLYING, LOST, MAX_STEPS, STEP_S
from sitl.proc import (
    Stopped,
    UsageError,
    die_with_parent,
    ignore_stop_signals,
    run_main,
    signals_deferred,
    stop_once_handlers,
)
from sitl.scenario import default_starts
from sitl.scenario_args import scenario_from_args
from sitl.sensors import gps_fix_m
from sitl.settings import WorldSettings
from sitl.signal_msg import SIGNAL_WAIT_S, SignalLog
from sitl.state import episode_state
from sitl.world import (
    SIGNAL_TRACE_FIELDS,
    end_flights,
    initial_state,
    resolve_step,
    trace_arrays,
    trace_state,
)

FINAL_LINGER_S = 0.3


def warm_kernels(grid, n: int, cooperative: bool) -> None:
    """Load (or compile and cache) the kernels the arbiter calls (state 0, phases 4-6, the end,
    the trace) with the argument types it uses, on a scratch record: before the barrier, and from
    ``mav-swarm warm``."""
    rules = WorldSettings(cooperative=cooperative).rules()
    st = episode_state(n)
    initial_state(st, np.zeros((n, 3)), 1.0, 1.0)
    resolve_step(grid, rules, 0, np.uint64(0), st)
    end_flights(0, st)
    trace_state(0, 0, st, trace_arrays(1, n))
    metres_to_e7(st.x_m[0], st.y_m[0], grid.origin_lat_deg, grid.origin_lon_deg)


class Arbiter:
    def __init__(self, args: argparse.Namespace):
        if args.count < 1:
            raise UsageError(f"--count must be >= 1, got {args.count}")
        if args.realtime and not args.speedup > 0:
            raise UsageError(f"--speedup must be > 0, got {args.speedup}")
        self.args = args
        if args.max_steps is not None and args.max_steps < 1:
            raise UsageError(f"--max-steps must be >= 1, got {args.max_steps}")
        self.max_steps = min(MAX_STEPS, args.max_steps or MAX_STEPS)
        self.sc = scenario_from_args(args)
        self.world = self.sc.world.replace(team_size=args.count)  # the team flown, in its record
        self.rules = self.world.rules()
        self.n = n = args.count
        self.grid = load_grid(args.grid, self.sc.map_data) if args.grid else build_grid(self.sc.map_data)
        self.lat0, self.lon0 = self.grid.origin_lat_deg, self.grid.origin_lon_deg
        self.st = st = episode_state(n)  # the episode's state (sitl.state); x0/y0, moved, tag_fired per step
        initial_state(st, default_starts(self.sc.map_data, n), *(float(v) for v in self.sc.target_xy()))
        self.x, self.y, self.heading, self.energy = st.x_m, st.y_m, st.heading_rad, st.energy
        self.reason, self.end_step, self.tag_distance = st.reason, st.end_step, st.tag_distance_m
        self.lat_e7 = np.zeros(n, dtype=np.int32)
        self.lon_e7 = np.zeros(n, dtype=np.int32)
        self.seed = np.uint64(self.sc.seed)
        for i in range(n):  # each MAV's GPS fix of state 0 (sitl.sensors; its vehicle sends the later ones)
            fix = gps_fix_m(self.rules, self.seed, 0, i, self.x[i], self.y[i])
            self.lat_e7[i], self.lon_e7[i] = metres_to_e7(*fix, self.lat0, self.lon0)
        self.n_sig = self.world.signals
        # The one trace schema, as the evaluator's Trace of one episode.
        self._tr1 = trace_arrays(1, n, self.n_sig)
        self.tr = {  # without signals, the keys (and bytes) of trace.npz before there were signals
            name: a[0]
            for name, a in self._tr1._asdict().items()
            if self.n_sig or name not in SIGNAL_TRACE_FIELDS
        }
        self.signals = (  # the autopilots' signals, listened to (module docstring)
            SignalLog(args.prefix, self.tr["signal"], self.max_steps) if self.n_sig else None
        )
        self.tr["late"] = np.zeros(MAX_STEPS + 1, np.bool_)  # step k was late (real time): a command was held
        self.late_steps = 0
        self.failsafe: dict[int, int] = {}
        self.lost: dict[int, int] = {}
        self.k = 0
        self.refused = 0  # bus messages dropped by their checks (sitl.bus_messages ... check)
        port = args.zenoh_port or zenoh_port_for(args.base_port)
        creds = read_secrets_fd(args.secrets_fd) if args.secrets_fd is not None else None
        self.bus = Bus.open_router(port, args.prefix, creds, n, listen=("127.0.0.1", *args.listen))
        keys = self.bus.keys
        # Exact keys, not wildcards: under the closed bus's access control a client learns that
        # its key has a subscriber only from a declaration on that very key.
        ready = [keys.ready_of(role, i) for i in range(n) for role in ("vehicle", "autopilot")]
        for key in (*ready, keys.ready_of("gs", 0), *(keys.move(i) for i in range(n)), keys.final_ack):
            self.bus.subscribe(key)
        if self.n_sig:  # listen only (module docstring): the autopilots' signals into the trace
            self.bus.subscribe(keys.signal_all)
        for key in (keys.state, keys.broadcast, keys.trace, keys.final):
            self.bus.declare(key)
        print(
            f"arbiter: zenoh router on tcp/{'+'.join(['127.0.0.1', *args.listen])}:{port}, prefix {args.prefix}, "
            f"{'closed (members only, access control, HMAC)' if creds else 'open (no credentials given)'}",
            flush=True,
        )

    def barrier(self) -> None:
        pids, refused = wait_ready(
            self.bus, self.n, not self.args.no_autopilots, self.args.expect_gs, self.args.ready_timeout
        )
        self.refused += refused
        print(f"arbiter: all ready {json.dumps(pids)}", flush=True)

    # ------------------------------------------------------------ steps
    def publish_state(self, over: bool) -> None:
        k = self.k
        self.bus.publish(
            self.bus.keys.state,
            StateMsg(
                k,
                over,
                self.st.tx_m,
                self.st.ty_m,
                self.st.target_state,
                self.x,
                self.y,
                self.reason,
                self.end_step,
            ).pack(),
        )
        tla, tlo = metres_to_e7(self.st.tx_m, self.st.ty_m, self.lat0, self.lon0)
        self.bus.publish(
            self.bus.keys.broadcast,
            BroadcastMsg(
                k,
                over,
                int(tla),
                int(tlo),
                self.st.target_state,
                self.lat_e7,
                self.lon_e7,
                (self.reason == FLYING).astype(np.uint8),
            ).pack(),
        )

    def publish_trace_row(self) -> None:
        """What step k - 1 sensed and decided and state k, for a recorder (``TraceRowMsg``)."""
        k, tr = self.k, self.tr
        prev = max(k - 1, 0)
        self.bus.publish(
            self.bus.keys.trace,
            TraceRowMsg(
                k,
                self.st.tx_m,
                self.st.ty_m,
                self.st.target_state,
                self.x,
                self.y,
                self.heading,
                self.energy,
                self.tag_distance,
                tr["turn_rad"][prev] if k else np.zeros(self.n),
                self.reason,
                self.end_step,
                tr["ranges_cm"][prev] if k else np.zeros((self.n, 3), np.int32),
                tr["tag"][prev] if k else np.zeros(self.n, np.bool_),
                None if self.signals is None else self.signals.flown(prev),  # none moved before step 0
            ).pack(),
        )

    def record_state(self) -> None:
        trace_state(0, self.k, self.st, self._tr1)

    def collect_moves(self, k: int) -> dict[int, MoveMsg]:
        """Moves of step k from every vehicle flying at state k; the silent ones are lost."""
        waiting = {i for i in range(self.n) if self.reason[i] == FLYING}
        moves: dict[int, MoveMsg] = {}
        deadline = time.monotonic() + self.args.lost_timeout
        while waiting:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            item = self.bus.get(left)
            if item is None:
                continue
            key, payload = item
            if self.take_signal(key, payload):
                continue
            if not key.startswith(self.bus.keys.prefix + "/move/"):
                continue  # a late ready or final_ack
            mv = MoveMsg.unpack(payload)
            if mv is None or key != self.bus.keys.move(mv.i):
                self.refused += 1  # garbage, or a move on another vehicle's key
                continue
            if mv.i not in waiting:
                continue  # a vehicle already lost, or a repeat of a move already taken
            problem = mv.check(mv.i, k)
            if problem is not None:
                if mv.k != k - 1:  # a repeat of the last step's move is normal, anything else is not
                    self.refused += 1
                    if self.refused <= 10:
                        print(f"arbiter: step {k}: refused a move of vehicle {mv.i}: {problem}", flush=True)
                continue
            moves[mv.i] = mv
            waiting.discard(mv.i)
        for i in sorted(waiting):
            self.reason[i] = LOST
            self.end_step[i] = k
            self.lost[i] = k
            self.tr["reason"][k, i] = LOST  # last heard of at state k: its flight ends there (end_step k)
            print(
                f"arbiter: vehicle {i} silent for {self.args.lost_timeout:g} s in step {k}: lost", flush=True
            )
        return moves

    def take_signal(self, key: str, payload: bytes) -> bool:
        """A signal message into the trace (``sitl.signal_msg.SignalLog``); True when ``key`` was one."""
        if self.signals is None:
            return False
        taken = self.signals.take(key, payload)
        self.refused += taken is False
        return taken is not None

    def await_signals(self, k: int, moves: dict[int, MoveMsg]) -> None:
        """With signals, wait for the step-``k`` signal of every vehicle that moved in it, for the
        step's trace row (they travel beside the barrier: an autopilot sends its signal before its
        command, but on another link); one missing after ``SIGNAL_WAIT_S`` reads 0 and its
        autopilot is not waited for again until it is heard (``SignalLog``)."""
        log = self.signals
        if log is None:
            return
        deadline = time.monotonic() + SIGNAL_WAIT_S
        while log.awaited(k, moves) and (left := deadline - time.monotonic()) > 0:
            item = self.bus.get(left)
            if item is not None:
                self.take_signal(*item)
        for i in log.awaited(k, moves):
            log.unheard.add(i)
            print(
                f"arbiter: step {k}: no signal of autopilot {i} in {SIGNAL_WAIT_S:g} s; it reads 0",
                flush=True,
            )

    def step(self) -> bool:
        """Run step k (phases 4-6 here, 2-3 in the vehicles), record state k + 1 and publish its
        trace row; True when the episode is over. Only the wait for the moves can be interrupted:
        once they are in, the step is resolved and recorded whole."""
        moves = self.collect_moves(self.k)
        self.await_signals(self.k, moves)
        with signals_deferred():
            over = self.resolve(moves)
            self.record_state()
            self.publish_trace_row()
        return over

    def resolve(self, moves: dict[int, MoveMsg]) -> bool:
        """Phases 4-6 of step k from the vehicles' moves; k becomes k + 1."""
        k = self.k
        late = any(mv.flags & MOVE_LATE for mv in moves.values())
        st = self.st
        st.moved[:] = False
        st.tag_fired[:] = False
        st.x0_m[:] = st.x_m
        st.y0_m[:] = st.y_m
        for i, mv in moves.items():
            st.moved[i] = True
            if self.signals is not None:
                self.signals.moved[k, i] = True
            self.x[i], self.y[i], self.heading[i], self.energy[i] = mv.x_m, mv.y_m, mv.heading_rad, mv.energy
            self.reason[i], self.end_step[i] = mv.reason, mv.end_step
            st.tag_fired[i] = bool(mv.flags & MOVE_TAG)
            self.lat_e7[i], self.lon_e7[i] = mv.lat_e7, mv.lon_e7
            self.tr["ranges_cm"][k, i] = mv.range_cm
            self.tr["turn_rad"][k, i] = mv.turn_rad
            self.tr["tag"][k, i] = st.tag_fired[i]
            if mv.flags & MOVE_FAILSAFE and i not in self.failsafe:
                self.failsafe[i] = k
        over = resolve_step(self.grid, self.rules, k, self.seed, st)
        over = bool(over)
        self.k = k + 1
        if self.args.realtime and time.monotonic() > self.t0 + self.k * self.period_s:
            late = True
        if late:
            self.tr["late"][k] = True
            self.late_steps += 1
            if self.late_steps <= 10:
                who = sorted(i for i, mv in moves.items() if mv.flags & MOVE_LATE)
                print(
                    f"arbiter: step {k} late (commands held by {who or 'none'}; "
                    f"{time.monotonic() - self.t0 - self.k * self.period_s:+.3f} s against the clock)",
                    flush=True,
                )
        if over or self.k >= self.max_steps:
            end_flights(self.k, self.st)
            return True
        return False

    def warm_up(self) -> None:
        warm_kernels(self.grid, self.n, self.world.cooperative)

    def run(self) -> int:
        self.warm_up()
        self.barrier()
        self.period_s = STEP_S / self.args.speedup
        self.t0 = time.monotonic()
        t_start = time.perf_counter()
        interrupted = None
        stop_once_handlers()  # from the first step on, a stop ends the flight with its record
        try:
            with signals_deferred():
                self.record_state()
                self.publish_trace_row()
            while True:
                if self.args.realtime:
                    wait = self.t0 + self.k * self.period_s - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                self.publish_state(over=False)
                if self.step():
                    break
        except (KeyboardInterrupt, Stopped) as exc:
            interrupted = "SIGINT" if isinstance(exc, KeyboardInterrupt) else str(exc) or "SIGTERM"
            ignore_stop_signals()
        wall = time.perf_counter() - t_start
        if interrupted is not None:  # flights still going end as 'flying' at the last state reached
            end_flights(self.k, self.st)
        self.publish_state(over=True)
        outcome = self.outcome(wall)
        if interrupted is not None:
            outcome["interrupted"] = {"step": int(self.k), "by": interrupted}
        self.finish(outcome, linger=interrupted is None)
        if interrupted is not None:
            print(f"arbiter: interrupted ({interrupted}) at step {self.k}", flush=True)
            return 130 if interrupted == "SIGINT" else 143
        print(
            f"arbiter: over after {self.k} steps in {wall:.2f} s "
            f"({self.k * STEP_S / max(wall, 1e-9):.1f}x real time)",
            flush=True,
        )
        return 0

    def outcome(self, wall_s: float) -> dict:
        extra = {
            "late_steps": int(self.late_steps),
            "clock": "realtime" if self.args.realtime else "lockstep",
            "refused_bus_messages": int(self.refused + self.bus.refused),
            "lost": [{"id": i, "step": s} for i, s in sorted(self.lost.items())],
            "failsafe": [{"id": i, "step": s} for i, s in sorted(self.failsafe.items())],
            "wall_s": round(wall_s, 3),
        }
        return outcome_dict(
            map_name=self.sc.map_data.name,
            seed=self.sc.seed,
            cooperative=self.sc.cooperative,
            steps=self.k,
            target_state=self.st.target_state,
            target_pos_m=(self.st.tx_m, self.st.ty_m),
            end_reason=self.reason,
            end_step=self.end_step,
            end_pos_m=np.stack([self.x, self.y], axis=1),
            energy_left=self.energy,
            tag_distance_m=self.tag_distance,
            extra=extra,
            scenario=self.world.to_record(),  # the whole scenario flown, as the flags gave it
        )

    def finish(self, outcome: dict, linger: bool = True) -> None:
        if self.signals is not None:
            self.signals.keep_flown()
        buf = io.BytesIO()
        np.savez(buf, steps=np.int64(self.k), map=np.array(self.world.map), **self.tr)
        trace_npz = buf.getvalue()
        if self.args.outcome:
            atomic_write_bytes(
                self.args.outcome, (json.dumps(outcome, indent=2) + "\n").encode(), durable=False
            )
        if self.args.trace:
            atomic_write_bytes(self.args.trace, trace_npz, durable=False)
        self.bus.publish(self.bus.keys.final, pack_final(outcome, trace_npz))
        acks = 0
        # Ground stations of the barrier acknowledge; one that attached on its own gets a moment.
        # Interrupted: the ground station got the signal too and is storing what it has, so a
        # moment for its acknowledgement, not the full wait.
        wait_s = self.args.final_wait if self.args.expect_gs else FINAL_LINGER_S
        deadline = time.monotonic() + (wait_s if linger else min(wait_s, 1.0))
        while (acks < self.args.expect_gs or not self.args.expect_gs) and time.monotonic() < deadline:
            item = self.bus.get(deadline - time.monotonic())
            if item is not None and item[0] == self.bus.keys.final_ack:
                acks += 1

    def close(self) -> None:
        self.bus.close()


def main(argv: list[str] | None = None) -> int:
    def go() -> int:
        die_with_parent()
        args = build_parser().parse_args(argv)
        a = Arbiter(args)
        try:
            return a.run()
        finally:
            a.close()

    return run_main("mav-sitl-arbiter", go)


if __name__ == "__main__":
    sys.exit(main())
