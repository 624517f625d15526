"""Constants of the paper's world (``docs/MODEL.md``), in SI units, one place for all of them.

The fast world model, the SITL processes, evolution and the oracle all read these names; nothing
else in the project writes one of these numbers down again. The constants that ``maps`` and the
autopilot's policy read are written in ``maps/constants.py`` (the bottom layer) and re-exported
here, so every ``from sitl.params import X`` keeps working.
"""

import math

# The constants maps and the autopilot's policy read live in maps.constants (the bottom layer);
# re-exported here so that this module names every constant of the world.
from maps.constants import (  # noqa: F401
    COLLISION_DISTANCE_M,
    EARTH_RADIUS_M,
    MAX_TURN_RAD,
    SIGNALS_MAX,
    SONAR_NO_HIT_CM,
    SONAR_RANGE_CM,
    SONAR_RANGE_M,
    SPEED_M_S,
    START_INSET_M,
    STEP_LENGTH_M,
    STEP_S,
    TARGET_CLEARANCE_M,
    TEAM_SIZE,
    TEAM_SIZE_MAX,
    TEAMMATE_NEARBY_M,
)

ENERGY_START = 5000.0  # energy units at take-off
ENERGY_PER_STEP = 2.14  # energy units per step flown

SONAR_OFFSETS_RAD = (-math.pi / 4.0, 0.0, math.pi / 4.0)  # left, front, right of the heading
SONAR_BEAM_MAX_DEG = 90.0  # widest sonar beam (full width): the three sonars' axes are 45 degrees apart
BODY_RADIUS_M = 1.0  # m, a MAV's and the target's disc as the sonar sees it

TAG_RADIUS_M = 2.2  # m, a tag this close counts
APPROACH_RADIUS_M = 56.0  # m, a tag this close counts as an approach (experiment B)
TAG_WINDOW_STEPS = 10  # steps a tagged target waits for the second tag

EVADER_DETECT_M = 15.0  # m, the evader may detect a MAV strictly closer than this
EVADER_DETECT_P = 0.5  # probability per MAV per step
EVADER_RELEASE_M = 38.0  # m, it stops fleeing once its pursuer is farther than this
EVADER_DODGE_DEG = (0.0, 22.5, -22.5, 45.0, -45.0, 67.5, -67.5, 90.0, -90.0)  # tried in order

EVADER_CLEARANCE_MAX_M = (
    10.0  # m, the largest world.evader_clearance_m (the grid's near lists reach this far)
)

# End reasons, as stored in the int8 arrays of the world state.
FLYING, TAG, EDGE, BUILDING, COLLISION, ENERGY, LOST = 0, 1, 2, 3, 4, 5, 6
END_REASON_NAMES = ("flying", "tag", "edge", "building", "collision", "energy", "lost")

# Target states.
UNTAGGED, TAGGED, CAPTURED = 0, 1, 2
TARGET_STATE_NAMES = ("untagged", "tagged", "captured")

# Random streams of the counter-based generator (sitl/rng.py).
STREAM_DETECT = 0
STREAM_PLACE = 1
# Sensor impairments (sitl/sensors.py): a Gaussian takes two streams (Box-Muller), the sonar's
# per sensor (left, front, right = 0, 1, 2) at STREAM_SONAR_* + sensor.
STREAM_GPS_A = 2  # with STREAM_GPS_B: one Box-Muller pair, x then y
STREAM_GPS_B = 3
STREAM_COMPASS_A = 4
STREAM_COMPASS_B = 5
STREAM_SONAR_A = 8  # 8, 9, 10
STREAM_SONAR_B = 12  # 12, 13, 14
STREAM_SONAR_DROP = 16  # 16, 17, 18
# Upper bounds of the impairment keys (far past any real sensor; they keep a typo from flying).
GPS_NOISE_MAX_M = 50.0
GPS_QUANTUM_MAX_M = 50.0
COMPASS_NOISE_MAX_DEG = 90.0
SONAR_NOISE_MAX_CM = 500.0
# Link impairments (sitl/link_loss.py): the loss draw of a message of step j at (seed, j, MAV, stream).
STREAM_LINK_SENSOR = 20  # the vehicle's sensor message of state j, to its autopilot
STREAM_LINK_COMMAND = 21  # the autopilot's command for step j, to its vehicle
LINK_DELAY_MAX_STEPS = 50  # the longest link delay, steps (7.3 s; it keeps a typo from flying)
SIGNAL_RANGE_MAX_M = 10000.0  # m, the largest world.signal_range_m (past every map's diagonal)

# A cap on the steps of an episode, one more than the last step energy allows (2336): never reached.
MAX_STEPS = int(ENERGY_START // ENERGY_PER_STEP) + 1
