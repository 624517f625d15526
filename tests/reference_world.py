"""The plain-Python reference world: a second, separately written implementation of docs/MODEL.md.

This module is an ORACLE ONLY. It exists so that tests can check "the fast world equals a
separately written reference, step by step" and so that the benchmark has a slow baseline. It is
never used by the ground station, the SITL processes or evolution.

What it owns, all written again from MODEL.md and deliberately sharing no code with the fast
path (no ``sitl.world``, ``sitl.rng``, ``maps.wire``, ``autopilot`` or ``evolve`` imports, no
numpy or numba in anything that steps):

- ``uniform01``: the counter-based splitmix64 generator, on Python ints masked to 64 bits;
- the geodesy / wire round trips (lat_e7/lon_e7, centidegree heading, centimetre ranges) and the
  float32 steering round trip (via ``struct``);
- the sonar: three rays cast against every building edge (no spatial grid) and every disc, or
  with a sonar beam, every disc tested against each sonar's wedge;
- the input encoding and the network forward pass (rational sigmoid, bias first);
- the episode: target placement by rejection sampling, default starts, and the seven phases of
  MODEL.md "One step", one MAV at a time, in Python floats.

Every formula is written in MODEL.md's operation order so that IEEE float64 results agree bit for
bit with any other faithful implementation. Where MODEL.md left a choice open to this reader, the
reading taken is marked ``AMBIGUITY:`` in a comment. In short:

- (resolved, no longer an ambiguity: MODEL.md wraps default start headings into [0, 2*pi)
  with psi - 2*pi*floor(psi / (2*pi)); ``default_starts`` does so);
- a MAV that dies keeps p' as its end position and energy' (it paid for the fatal step);
- every MAV whose tag fired ends `tag` even after the target was captured earlier in the same
  step; a counted tag on a captured target changes nothing;
- the evader's sub-steps a, b, c run in sequence on the updated state (released in (a) ->
  may detect again in (b) of the same step); delta = deg * pi / 180; a + delta is not wrapped;
  the move's r is p' - p (not s*(sin, cos));
- placement: "inside" is shapely ``Point.within(enclosure)``; edge clearance is the shapely
  distance to the map's boundary ring; search gives up with ValueError after 1,000,000 tries;
- a map's own ``start_poses[4]`` replace the default corners when present.
"""

from __future__ import annotations

import math
import struct

from shapely.geometry import LineString, Point

from sitl.params import (
    BODY_RADIUS_M,
    COLLISION_DISTANCE_M,
    EARTH_RADIUS_M,
    ENERGY_PER_STEP,
    ENERGY_START,
    EVADER_DETECT_M,
    EVADER_DETECT_P,
    EVADER_DODGE_DEG,
    EVADER_RELEASE_M,
    MAX_TURN_RAD,
    SONAR_NO_HIT_CM,
    SONAR_RANGE_CM,
    SONAR_RANGE_M,
    START_INSET_M,
    STEP_LENGTH_M,
    STEP_S,
    STREAM_DETECT,
    STREAM_PLACE,
    TAG_RADIUS_M,
    TAG_WINDOW_STEPS,
    TARGET_CLEARANCE_M,
    TEAM_SIZE,
    TEAMMATE_NEARBY_M,
)

TWO_PI = 2.0 * math.pi
HALF_SQRT = math.sqrt(0.5)  # h of MODEL.md "Sensing"
DEG = math.pi / 180.0
MAX_PLACEMENT_ATTEMPTS = 1_000_000

N_IN_INDIVIDUAL, N_HIDDEN_INDIVIDUAL = 7, 15
N_IN_COOPERATIVE, N_HIDDEN_COOPERATIVE = 9, 18

# ---------------------------------------------------------------------------------------------
# Counter-based random numbers
# ---------------------------------------------------------------------------------------------
_M64 = 0xFFFFFFFFFFFFFFFF


def _mix(z: int) -> int:
    """splitmix64 finaliser on a Python int kept in [0, 2**64)."""
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
    return z ^ (z >> 31)


def uniform01(seed: int, step: int, mav: int, stream: int) -> float:
    """u(seed, step, mav, stream) in [0, 1); all keys taken modulo 2**64."""
    h = _mix((int(seed) + 0x9E3779B97F4A7C15) & _M64)
    h = _mix(h ^ ((int(step) + 0x632BE59BD9B4E019) & _M64))
    h = _mix(h ^ ((int(mav) + 0x8CB92BA72F3D8DD7) & _M64))
    h = _mix(h ^ ((int(stream) + 0xD6E8FEB86659FD93) & _M64))
    return (h >> 11) * (2.0**-53)


# ---------------------------------------------------------------------------------------------
# Wire units
# ---------------------------------------------------------------------------------------------
def round_half_up(v: float) -> int:
    return math.floor(v + 0.5)


def _cos_lat0(lat0: float) -> float:
    return math.cos(lat0 * math.pi / 180)


def position_wire(x: float, y: float, lat0: float, lon0: float) -> tuple[float, float]:
    """(x, y) after the lat_e7/lon_e7 round trip (GLOBAL_POSITION_INT and the target broadcast)."""
    r = EARTH_RADIUS_M
    lat_deg = lat0 + (y / r) * (180 / math.pi)
    lon_deg = lon0 + (x / (r * _cos_lat0(lat0))) * (180 / math.pi)
    lat_e7 = round_half_up(lat_deg * 1e7)
    lon_e7 = round_half_up(lon_deg * 1e7)
    y_wire = (lat_e7 / 1e7 - lat0) * (math.pi / 180) * r
    x_wire = (lon_e7 / 1e7 - lon0) * (math.pi / 180) * (r * _cos_lat0(lat0))
    return x_wire, y_wire


def heading_cdeg(psi: float) -> int:
    return round_half_up(psi * (180 / math.pi) * 100) % 36000


def heading_wire(psi: float) -> float:
    return heading_cdeg(psi) * (math.pi / 18000)


def range_cm(r: float | None) -> int:
    """DISTANCE_SENSOR.current_distance: centimetres, 3001 for 'nothing in range'."""
    if r is None:
        return SONAR_NO_HIT_CM
    return round_half_up(r * 100)


def _float32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", v))[0]


def steering_wire(turn: float) -> float:
    """The turn the vehicle applies after SET_ATTITUDE_TARGET.body_yaw_rate (float32, rad/s)."""
    yaw_rate = _float32(float(turn) / STEP_S)
    t = yaw_rate * STEP_S
    # clip(t, lo, hi) read as min(max(t, lo), hi).
    return min(max(t, -MAX_TURN_RAD), MAX_TURN_RAD)


# ---------------------------------------------------------------------------------------------
# Network
# ---------------------------------------------------------------------------------------------
def genome_length(n_in: int, n_hidden: int, n_out: int = 2) -> int:
    return n_hidden * (n_in + 1) + n_out * (n_hidden + 1)


def _sigmoid(a: float) -> float:
    return 0.5 + 0.5 * a / (1 + abs(a))


def forward(genome, n_in: int, n_hidden: int, inputs) -> tuple[float, float]:
    """Outputs (o0, o1) of the n_in-n_hidden-2 network; genome neuron-major, bias first."""
    g = [float(v) for v in genome]
    if len(g) != genome_length(n_in, n_hidden):
        raise ValueError(f"genome has {len(g)} genes, expected {genome_length(n_in, n_hidden)}")
    x = [float(v) for v in inputs]
    if len(x) != n_in:
        raise ValueError(f"{len(x)} inputs, expected {n_in}")
    pos = 0
    hidden = []
    for _j in range(n_hidden):
        a = g[pos]
        pos += 1
        for i in range(n_in):
            a = a + g[pos] * x[i]
            pos += 1
        hidden.append(_sigmoid(a))
    outs = []
    for _k in range(2):
        a = g[pos]
        pos += 1
        for j in range(n_hidden):
            a = a + g[pos] * hidden[j]
            pos += 1
        outs.append(_sigmoid(a))
    return outs[0], outs[1]


def elman_genome_length(n_in: int, n_hidden: int, n_out: int = 2) -> int:
    return n_hidden * (n_in + 1 + n_hidden) + n_out * (n_hidden + 1)


def forward_elman(genome, n_in: int, n_hidden: int, inputs, memory) -> tuple[float, float, list[float]]:
    """Outputs (o0, o1) of the Elman network and its new memory (MODEL.md, "Elman network"):
    hidden neuron j sums its bias, then w_j1 x_1 .. w_jI x_I, then u_j1 h_1(t-1) .. u_jH h_H(t-1);
    the outputs read the new hidden values. Genome neuron-major, bias first."""
    g = [float(v) for v in genome]
    if len(g) != elman_genome_length(n_in, n_hidden):
        raise ValueError(f"genome has {len(g)} genes, expected {elman_genome_length(n_in, n_hidden)}")
    x = [float(v) for v in inputs]
    prev = [float(v) for v in memory]
    pos = 0
    hidden = []
    for _j in range(n_hidden):
        a = g[pos]
        pos += 1
        for i in range(n_in):
            a = a + g[pos] * x[i]
            pos += 1
        for m in range(n_hidden):
            a = a + g[pos] * prev[m]
            pos += 1
        hidden.append(_sigmoid(a))
    outs = []
    for _k in range(2):
        a = g[pos]
        pos += 1
        for j in range(n_hidden):
            a = a + g[pos] * hidden[j]
            pos += 1
        outs.append(_sigmoid(a))
    return outs[0], outs[1], hidden


# ---------------------------------------------------------------------------------------------
# Geometry helpers (MODEL.md formulas, literally)
# ---------------------------------------------------------------------------------------------
def _segment_hits_edges(px: float, py: float, qx: float, qy: float, edges) -> bool:
    """Phase 3 / phase 6 test: does the move p -> q meet any edge a -> b?"""
    rx = qx - px
    ry = qy - py
    for ax, ay, bx, by in edges:
        ex = bx - ax
        ey = by - ay
        denom = rx * ey - ry * ex
        if abs(denom) < 1e-12:
            continue
        wx = ax - px
        wy = ay - py
        t = (wx * ey - wy * ex) / denom
        u = (wx * ry - wy * rx) / denom
        if 0 <= t <= 1 and 0 <= u <= 1:
            return True
    return False


def _point_segment_d2(x: float, y: float, edge) -> float:
    """Evader clearance: squared distance from (x, y) to the edge a -> b (MODEL.md, phase 6c)."""
    ax, ay, bx, by = edge
    vx = bx - ax
    vy = by - ay
    vv = vx * vx + vy * vy
    u = 0.0 if vv == 0 else min(1.0, max(0.0, ((x - ax) * vx + (y - ay) * vy) / vv))
    qx = ax + u * vx - x
    qy = ay + u * vy - y
    return qx * qx + qy * qy


def _ray_range(px: float, py: float, dx: float, dy: float, edges, discs) -> float | None:
    """Smallest t >= 0 (and <= SONAR_RANGE_M) along p + t*d over the edges and the discs."""
    best = None
    for ax, ay, bx, by in edges:
        ex = bx - ax
        ey = by - ay
        denom = dx * ey - dy * ex
        if abs(denom) < 1e-12:
            continue
        wx = ax - px
        wy = ay - py
        t = (wx * ey - wy * ex) / denom
        u = (wx * dy - wy * dx) / denom
        if t >= 0 and 0 <= u <= 1 and t <= SONAR_RANGE_M and (best is None or t < best):
            best = t
    rho = BODY_RADIUS_M
    for cx, cy in discs:
        mx = cx - px
        my = cy - py
        b = mx * dx + my * dy
        c2 = mx * mx + my * my - rho * rho
        if c2 <= 0:
            t = 0.0
        else:
            disc = b * b - c2
            if disc < 0:
                continue
            t = b - math.sqrt(disc)
            if t < 0:
                continue
        if t <= SONAR_RANGE_M and (best is None or t < best):
            best = t
    return best


def _beam_disc_range(
    px: float, py: float, dx: float, dy: float, cx: float, cy: float, cb: float, sb: float
) -> float | None:
    """MODEL.md "Sonar beam": the nearest point of the disc at c inside the wedge of half-angle
    beta (cos cb, sin sb) around d, or None when the disc misses the wedge (no range cap here)."""
    rho = BODY_RADIUS_M
    mx = cx - px
    my = cy - py
    d2 = mx * mx + my * my
    if d2 <= rho * rho:
        return 0.0
    dist = math.sqrt(d2)
    if mx * dx + my * dy >= dist * cb:
        return dist - rho
    sigma = 1.0 if dx * my - dy * mx >= 0 else -1.0
    ex = dx * cb - sigma * dy * sb
    ey = sigma * dx * sb + dy * cb
    b = mx * ex + my * ey
    disc = b * b - (d2 - rho * rho)
    if disc < 0:
        return None
    t = b - math.sqrt(disc)
    return t if t >= 0 else None


def _dist(ax: float, ay: float, bx: float, by: float) -> float:
    dx = ax - bx
    dy = ay - by
    return math.sqrt(dx * dx + dy * dy)


def map_edges(map_data) -> list[tuple[float, float, float, float]]:
    """Every building boundary segment (exteriors then holes, building by building) as floats."""
    out = []
    for poly in map_data.buildings:
        for ring in (poly.exterior, *poly.interiors):
            c = list(ring.coords)
            for i in range(len(c) - 1):
                out.append((float(c[i][0]), float(c[i][1]), float(c[i + 1][0]), float(c[i + 1][1])))
    return out


def place_target(map_data, seed: int) -> tuple[float, float]:
    """MODEL.md placement: rejection sampling on STREAM_PLACE, region by seed parity."""
    w = float(map_data.width_m)
    h = float(map_data.height_m)
    enclosure = map_data.enclosure
    inside = seed % 2 == 0  # Python %: -1 is odd, as -1 mod 2 = 1
    boundary = LineString([(0.0, 0.0), (w, 0.0), (w, h), (0.0, h), (0.0, 0.0)])
    for a in range(MAX_PLACEMENT_ATTEMPTS):
        x = uniform01(seed, a, 0, STREAM_PLACE) * w
        y = uniform01(seed, a, 1, STREAM_PLACE) * h
        pt = Point(x, y)
        if enclosure is not None:
            within = pt.within(enclosure)
            if within != inside:
                continue
        # AMBIGUITY: "at least TARGET_CLEARANCE_M from the map edge" read as the shapely distance
        # from the point to the map's boundary ring (0,0)-(W,0)-(W,H)-(0,H), >= 5.
        if boundary.distance(pt) < TARGET_CLEARANCE_M:
            continue
        if any(b.distance(pt) < TARGET_CLEARANCE_M for b in map_data.buildings):
            continue
        return x, y
    raise ValueError(f"map {map_data.name!r}: no target position found for seed {seed}")


def default_starts(map_data) -> list[tuple[float, float, float]]:
    poses = map_data.start_poses.get(TEAM_SIZE) if map_data.start_poses else None
    if poses:
        return [(float(p.x_m), float(p.y_m), float(p.heading_rad)) for p in poses]
    w = float(map_data.width_m)
    h = float(map_data.height_m)
    ins = START_INSET_M
    corners = [(ins, ins), (w - ins, ins), (w - ins, h - ins), (ins, h - ins)]
    # MODEL.md "Starts": psi = atan2(W/2 - x, H/2 - y), then psi = psi - 2*pi*floor(psi/(2*pi)),
    # so every start heading is in [0, 2*pi) (MAV 1's atan2 is negative and gains 2*pi). An earlier
    # version left it unwrapped; sin/cos of the unwrapped and the wrapped angle differ in the last
    # bits, so the first move of MAV 1 differed from the fast world's.
    out = []
    for x, y in corners:
        psi = math.atan2(w / 2 - x, h / 2 - y)
        psi = psi - TWO_PI * math.floor(psi / TWO_PI)
        out.append((x, y, psi))
    return out


# ---------------------------------------------------------------------------------------------
# The episode
# ---------------------------------------------------------------------------------------------
class RefMAV:
    """One vehicle. ``turn`` is the last turn applied (after the steering wire round trip),
    ``turn_cmd`` the last turn commanded (before it), ``tag`` the last tag output."""

    def __init__(self, x: float, y: float, heading: float):
        self.x = float(x)
        self.y = float(y)
        self.heading = float(heading)
        self.energy = float(ENERGY_START)
        self.flying = True
        self.end_reason = "flying"
        self.end_step = 0
        self.tag_distance: float | None = None
        self.turn = 0.0
        self.turn_cmd = 0.0
        self.tag = False
        self.start_x = self.x
        self.start_y = self.y
        # The tag output at the previous step, for the rising trigger; before the first step
        # there is none, which counts as high (so a rising trigger cannot fire at step 0).
        self.prev_tag_high = True
        self.memory: list[float] | None = None  # a recurrent controller's hidden values of the last step

    def __repr__(self) -> str:
        return (
            f"RefMAV(x={self.x!r}, y={self.y!r}, heading={self.heading!r}, energy={self.energy!r}, "
            f"end_reason={self.end_reason!r}, end_step={self.end_step})"
        )


class RefEpisode:
    def __init__(
        self,
        map_data,
        seed: int,
        *,
        cooperative: bool = False,
        evader_divisor: float | None = None,
        target_xy: tuple[float, float] | None = None,
        starts: list[tuple[float, float, float]] | None = None,
        record: bool = False,
        tag_trigger: str = "level",
        sonar_beam_deg: float = 0.0,
        evader_clearance_m: float = 0.0,
        controller: str = "feedforward",
        sensors=None,  # tests.reference_sensors.RefSensors: the sensor impairments; None: exact
        link=None,  # tests.reference_link.RefLink: the link impairments; None: every message at once
    ):
        self.sensors = sensors
        self.link = link
        if controller not in ("feedforward", "elman"):
            raise ValueError(f"controller: feedforward or elman, not {controller!r}")
        self.elman = controller == "elman"
        if tag_trigger not in ("level", "rising"):
            raise ValueError(f"tag_trigger: level or rising, not {tag_trigger!r}")
        self.tag_rising = tag_trigger == "rising"
        if not 0.0 <= sonar_beam_deg <= 90.0:
            raise ValueError(f"sonar_beam_deg: 0 to 90, not {sonar_beam_deg!r}")
        half = (float(sonar_beam_deg) * (math.pi / 180.0)) / 2.0
        self.beam = None if sonar_beam_deg == 0.0 else (math.cos(half), math.sin(half))
        if not 0.0 <= evader_clearance_m <= 10.0:
            raise ValueError(f"evader_clearance_m: 0 to 10, not {evader_clearance_m!r}")
        self.clearance = float(evader_clearance_m)
        self.map = map_data
        self.seed = int(seed)
        self.cooperative = bool(cooperative)
        self.evader_divisor = None if evader_divisor is None else float(evader_divisor)
        self.width = float(map_data.width_m)
        self.height = float(map_data.height_m)
        self.lat0 = float(map_data.origin_lat_deg)
        self.lon0 = float(map_data.origin_lon_deg)
        self.diag = math.sqrt(self.width * self.width + self.height * self.height)
        self.edges = map_edges(map_data)
        self.n_in = N_IN_COOPERATIVE if self.cooperative else N_IN_INDIVIDUAL
        self.n_hidden = N_HIDDEN_COOPERATIVE if self.cooperative else N_HIDDEN_INDIVIDUAL

        if target_xy is None:
            tx, ty = place_target(map_data, self.seed)
        else:
            tx, ty = float(target_xy[0]), float(target_xy[1])
        self.target_x = tx
        self.target_y = ty
        self.target_start = (tx, ty)
        self.target_state = "untagged"
        self.tagged_step: int | None = None
        self.fleeing_from: int | None = None

        if starts is None:
            starts = default_starts(map_data)
        self.mavs = [RefMAV(x, y, h) for x, y, h in starts]
        self.k = 0
        self.done = False
        # record=True: after each step, append snapshot() (MAVs' x, y, heading, flying; the
        # target's x, y, state and the id of the MAV it flees from) to self.trace.
        self.record = bool(record)
        self.trace: list[dict] = []

    # --- phase 1 ---------------------------------------------------------------------------
    def sonar_ranges_m(self, i: int) -> list[float | None]:
        """Left, front, right range in metres at state k; None = no hit within SONAR_RANGE_M."""
        m = self.mavs[i]
        s = math.sin(m.heading)
        c = math.cos(m.heading)
        h = HALF_SQRT
        dirs = [((s - c) * h, (c + s) * h), (s, c), ((s + c) * h, (c - s) * h)]
        discs = [(o.x, o.y) for j, o in enumerate(self.mavs) if j != i and o.flying]
        discs.append((self.target_x, self.target_y))
        if self.beam is None:
            return [_ray_range(m.x, m.y, dx, dy, self.edges, discs) for dx, dy in dirs]
        cb, sb = self.beam
        out = []
        for dx, dy in dirs:
            best = _ray_range(m.x, m.y, dx, dy, self.edges, [])
            for cx, cy in discs:
                t = _beam_disc_range(m.x, m.y, dx, dy, cx, cy, cb, sb)
                if t is not None and t <= SONAR_RANGE_M and (best is None or t < best):
                    best = t
            out.append(best)
        return out

    def observe(self, i: int) -> dict:
        """The wire values MAV i's autopilot receives at state k."""
        m = self.mavs[i]
        sn, k = self.sensors, self.k
        fix = (
            (lambda j, o: (o.x, o.y))
            if sn is None
            else (lambda j, o: sn.gps(uniform01, self.seed, k, j, o.x, o.y))
        )
        xw, yw = position_wire(*fix(i, m), self.lat0, self.lon0)
        txw, tyw = position_wire(self.target_x, self.target_y, self.lat0, self.lon0)  # the broadcast: exact
        mates = [
            position_wire(*fix(j, o), self.lat0, self.lon0)
            for j, o in enumerate(self.mavs)
            if j != i and o.flying
        ]
        psi = m.heading if sn is None else sn.compass(uniform01, self.seed, k, i, m.heading)
        ranges = [range_cm(r) for r in self.sonar_ranges_m(i)]
        if sn is not None:
            ranges = [sn.sonar(uniform01, self.seed, k, i, s, rc) for s, rc in enumerate(ranges)]
        return {
            "x_wire": xw,
            "y_wire": yw,
            "heading_wire": heading_wire(psi),
            "target_x_wire": txw,
            "target_y_wire": tyw,
            "ranges_cm": ranges,
            "target_tagged": self.target_state == "tagged",
            "teammates_wire": mates,
        }

    def inputs(self, i: int) -> list[float]:
        ob = self.observe(i)
        if self.link is not None:
            ob = self.link.observation(uniform01, self.seed, self.k, i, ob)
        dx = ob["target_x_wire"] - ob["x_wire"]
        dy = ob["target_y_wire"] - ob["y_wire"]
        d = math.sqrt(dx * dx + dy * dy)
        x1 = min(round_half_up(d) / self.diag, 1.0)
        beta = math.atan2(dx, dy)
        rel = beta - ob["heading_wire"]
        rel = rel - TWO_PI * math.floor((rel + math.pi) / TWO_PI)
        sector = math.floor((rel + math.pi / 8) / (math.pi / 4)) % 8
        g = sector ^ (sector >> 1)
        out = [x1, float((g >> 2) & 1), float((g >> 1) & 1), float(g & 1)]
        for rc in ob["ranges_cm"]:
            out.append(1 - rc / SONAR_RANGE_CM if rc <= SONAR_RANGE_CM else 0.0)
        if self.cooperative:
            out.append(1.0 if ob["target_tagged"] else 0.0)
            near = False
            for mx, my in ob["teammates_wire"]:
                ex = mx - ob["x_wire"]
                ey = my - ob["y_wire"]
                if math.sqrt(ex * ex + ey * ey) <= TEAMMATE_NEARBY_M:
                    near = True
            out.append(1.0 if near else 0.0)
        return out

    def controller(self, genome, i: int) -> tuple[float, bool]:
        """Phase 1 for one MAV: (turn before the wire round trip, tag output high)."""
        if self.elman:
            m = self.mavs[i]
            if m.memory is None:
                m.memory = [0.0] * self.n_hidden  # h(-1) = 0
            o0, o1, m.memory = forward_elman(genome, self.n_in, self.n_hidden, self.inputs(i), m.memory)
        else:
            o0, o1 = forward(genome, self.n_in, self.n_hidden, self.inputs(i))
        return (2 * o0 - 1) * MAX_TURN_RAD, o1 > 0.5

    # --- phases 2..7 ------------------------------------------------------------------------
    def step(self, turns, tags) -> None:
        if self.done:
            raise RuntimeError("episode is over")
        k = self.k
        n = len(self.mavs)
        if len(turns) != n or len(tags) != n:
            raise ValueError(f"need {n} turns and {n} tags")
        L = STEP_LENGTH_M
        W = self.width
        H = self.height
        movers = [i for i in range(n) if self.mavs[i].flying]
        old = {}

        # 2. move + energy
        for i in movers:
            m = self.mavs[i]
            old[i] = (m.x, m.y)
            m.turn_cmd = float(turns[i])
            m.turn = steering_wire(m.turn_cmd)
            m.tag = bool(tags[i])
            if self.link is not None:
                m.turn, m.tag = self.link.command(uniform01, self.seed, k, i, m.turn, m.tag)
            psi = m.heading + m.turn
            psi = psi - TWO_PI * math.floor(psi / TWO_PI)
            m.heading = psi
            m.x = m.x + L * math.sin(psi)
            m.y = m.y + L * math.cos(psi)
            m.energy = m.energy - ENERGY_PER_STEP

        # 3. own deaths, first that applies
        for i in movers:
            m = self.mavs[i]
            px, py = old[i]
            if m.x < 0 or m.x > W or m.y < 0 or m.y > H:
                self._end(m, "edge", k)
            elif _segment_hits_edges(px, py, m.x, m.y, self.edges):
                self._end(m, "building", k)
            elif m.energy < ENERGY_PER_STEP:
                self._end(m, "energy", k)

        # 4. teammate collisions (all pairs tested before any is removed)
        alive = [i for i in movers if self.mavs[i].flying]
        hit = set()
        lim = COLLISION_DISTANCE_M * COLLISION_DISTANCE_M
        for a in range(len(alive)):
            for b in range(a + 1, len(alive)):
                i, j = alive[a], alive[b]
                mi, mj = self.mavs[i], self.mavs[j]
                (xi, yi), (xj, yj) = old[i], old[j]
                px = xi - xj
                py = yi - yj
                vx = (mi.x - xi) - (mj.x - xj)
                vy = (mi.y - yi) - (mj.y - yj)
                vv = vx * vx + vy * vy
                if vv == 0:
                    ts = 0.0
                else:
                    ts = min(max(-(px * vx + py * vy) / vv, 0.0), 1.0)
                qx = px + ts * vx
                qy = py + ts * vy
                if qx * qx + qy * qy <= lim:
                    hit.add(i)
                    hit.add(j)
        for i in sorted(hit):
            self._end(self.mavs[i], "collision", k)

        # 5. tags, in id order; distance to the target at state k (it has not moved yet)
        for i in movers:
            m = self.mavs[i]
            if not (m.flying and m.tag):
                continue
            self._end(m, "tag", k)
            dx = self.target_x - m.x
            dy = self.target_y - m.y
            m.tag_distance = math.sqrt(dx * dx + dy * dy)
            if m.tag_distance <= TAG_RADIUS_M:
                if not self.cooperative:
                    self.target_state = "captured"
                elif self.target_state == "untagged":
                    self.target_state = "tagged"
                    self.tagged_step = k
                elif self.target_state == "tagged":
                    self.target_state = "captured"
                # AMBIGUITY: a counted tag on an already captured target (a third tag in the
                # same step) changes nothing.
        if self.cooperative and self.target_state == "tagged" and k - self.tagged_step >= TAG_WINDOW_STEPS:
            self.target_state = "untagged"
            # AMBIGUITY: tagged_step keeps its old value once the target is untagged again; it
            # is only read while the state is `tagged`.

        # 6. the evader moves
        if self.evader_divisor is not None and self.target_state != "captured":
            self._evade(k)

        # 7. end of episode
        self.k = k + 1
        for m in self.mavs:
            if m.flying:
                m.end_step = self.k
        if self.target_state == "captured" or not any(m.flying for m in self.mavs):
            self.done = True
        if self.record:
            self.trace.append(self.snapshot())

    def snapshot(self) -> dict:
        """State k as one trace entry: {"k", "mavs": [(x, y, heading, flying)],
        "target": (x, y, state, fleeing_from)}. ``trace[n]`` is the snapshot after step n, i.e.
        of state n + 1; call this before the first step for state 0."""
        return {
            "k": self.k,
            "mavs": [(m.x, m.y, m.heading, m.flying) for m in self.mavs],
            "target": (self.target_x, self.target_y, self.target_state, self.fleeing_from),
        }

    def _end(self, m: RefMAV, reason: str, k: int) -> None:
        m.flying = False
        m.end_reason = reason
        m.end_step = k + 1

    def _evade(self, k: int) -> None:
        tx, ty = self.target_x, self.target_y
        # a. stop fleeing
        # AMBIGUITY: a, b, c are evaluated in sequence on the updated state: a target that stops
        # fleeing in (a) is "not fleeing" in (b) of the same step and may detect a MAV (draws at
        # step k); it then flees from it in (c) in that step.
        if self.fleeing_from is not None:
            j = self.mavs[self.fleeing_from]
            if not j.flying or _dist(tx, ty, j.x, j.y) > EVADER_RELEASE_M:
                self.fleeing_from = None
        # b. detection
        if self.fleeing_from is None:
            for i, m in enumerate(self.mavs):
                if m.flying and _dist(tx, ty, m.x, m.y) < EVADER_DETECT_M:
                    if uniform01(self.seed, k, i, STREAM_DETECT) < EVADER_DETECT_P:
                        self.fleeing_from = i
                        break
        # c. flee
        if self.fleeing_from is None:
            return
        j = self.mavs[self.fleeing_from]
        s = STEP_LENGTH_M / self.evader_divisor
        a = math.atan2(tx - j.x, ty - j.y)
        for deg in EVADER_DODGE_DEG:
            # AMBIGUITY: delta in radians = deg * pi / 180 (for these nine values identical to
            # deg * (pi / 180) and math.radians(deg)); the direction a + delta is not wrapped.
            theta = a + deg * math.pi / 180.0
            nx = tx + s * math.sin(theta)
            ny = ty + s * math.cos(theta)
            c = self.clearance
            if not (c <= nx <= self.width - c and c <= ny <= self.height - c):
                continue
            if _segment_hits_edges(tx, ty, nx, ny, self.edges):
                continue
            if c > 0 and any(_point_segment_d2(nx, ny, e) < c * c for e in self.edges):
                continue
            self.target_x, self.target_y = nx, ny
            return
        # none free: it stays

    # --- drivers ----------------------------------------------------------------------------
    def step_with_genome(self, genome) -> None:
        """Phase 1 for every flying MAV (all at state k), then phases 2..7."""
        n = len(self.mavs)
        turns = [0.0] * n
        tags = [False] * n
        for i, m in enumerate(self.mavs):
            if m.flying:
                turns[i], high = self.controller(genome, i)
                # level: fires whenever high; rising: only when it turns high.
                tags[i] = high and not (self.tag_rising and m.prev_tag_high)
                m.prev_tag_high = high
        self.step(turns, tags)

    def run(self, genome, max_steps: int = 10_000) -> dict:
        genome = [float(v) for v in genome]
        want = (elman_genome_length if self.elman else genome_length)(self.n_in, self.n_hidden)
        if len(genome) != want:
            raise ValueError("genome length does not match the mode")
        while not self.done and self.k < max_steps:
            self.step_with_genome(genome)
        return self.outcome()

    def outcome(self) -> dict:
        return {
            "schema_version": 1,
            "map": self.map.name,
            "seed": self.seed,
            "cooperative": self.cooperative,
            "steps": self.k,
            "target": {"state": self.target_state, "position_m": [self.target_x, self.target_y]},
            "mavs": [
                {
                    "id": i,
                    "end_reason": m.end_reason,
                    "end_step": m.end_step if not m.flying else self.k,
                    "end_position_m": [m.x, m.y],
                    "energy_left": m.energy,
                    "tag_distance_m": m.tag_distance,
                }
                for i, m in enumerate(self.mavs)
            ],
        }
