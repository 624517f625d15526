"""Constants of the paper's world (``docs/MODEL.md``), in SI units, one place for all of them.

The fast world model, the SITL processes, the autopilot's input encoding and the oracle all read
these names; nothing else in the project writes one of these numbers down again.
"""

import math

STEP_LENGTH_M = 2.24  # m flown per step (55 km/h)
SPEED_M_S = 55.0 / 3.6  # m/s
STEP_S = STEP_LENGTH_M / SPEED_M_S  # s of simulated time per step (~0.1466)
MAX_TURN_RAD = 20.0 * math.pi / 180.0  # rad per step, either way

ENERGY_START = 5000.0  # energy units at take-off
ENERGY_PER_STEP = 2.14  # energy units per step flown

SONAR_RANGE_M = 30.0  # m, each of the three rays
SONAR_RANGE_CM = 3000  # the same, in the wire unit of DISTANCE_SENSOR
SONAR_NO_HIT_CM = SONAR_RANGE_CM + 1  # current_distance when nothing is in range (max + 1)
SONAR_OFFSETS_RAD = (-math.pi / 4.0, 0.0, math.pi / 4.0)  # left, front, right of the heading
SONAR_BEAM_MAX_DEG = 90.0  # widest sonar beam (full width): the three sonars' axes are 45 degrees apart
BODY_RADIUS_M = 1.0  # m, a MAV's and the target's disc as the sonar sees it
COLLISION_DISTANCE_M = 2.0  # m, teammates closer than this during a step collide

TAG_RADIUS_M = 2.2  # m, a tag this close counts
APPROACH_RADIUS_M = 56.0  # m, a tag this close counts as an approach (experiment B)
TEAMMATE_NEARBY_M = 30.0  # m, cooperative "teammate nearby" input
TAG_WINDOW_STEPS = 10  # steps a tagged target waits for the second tag

EVADER_DETECT_M = 15.0  # m, the evader may detect a MAV strictly closer than this
EVADER_DETECT_P = 0.5  # probability per MAV per step
EVADER_RELEASE_M = 38.0  # m, it stops fleeing once its pursuer is farther than this
EVADER_DODGE_DEG = (0.0, 22.5, -22.5, 45.0, -45.0, 67.5, -67.5, 90.0, -90.0)  # tried in order

START_INSET_M = 10.0  # m, default start poses sit this far in from each corner
TARGET_CLEARANCE_M = 5.0  # m, random targets keep this far from buildings and the map edge
EVADER_CLEARANCE_MAX_M = 10.0  # m, the largest world.evader_clearance_m (the grid's near lists reach this far)
EARTH_RADIUS_M = 6378137.0  # m, WGS-84 equatorial radius for the local projection

TEAM_SIZE = 4

# End reasons, as stored in the int8 arrays of the world state.
FLYING, TAG, EDGE, BUILDING, COLLISION, ENERGY, LOST = 0, 1, 2, 3, 4, 5, 6
END_REASON_NAMES = ("flying", "tag", "edge", "building", "collision", "energy", "lost")

# Target states.
UNTAGGED, TAGGED, CAPTURED = 0, 1, 2
TARGET_STATE_NAMES = ("untagged", "tagged", "captured")

# Random streams of the counter-based generator (sitl/rng.py).
STREAM_DETECT = 0
STREAM_PLACE = 1

# A cap on the steps of an episode, one more than the last step energy allows (2336): never reached.
MAX_STEPS = int(ENERGY_START // ENERGY_PER_STEP) + 1
