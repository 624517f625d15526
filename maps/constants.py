"""The constants of the paper's world (``docs/MODEL.md``) that the map, the wire units and the
autopilot's policy read, in SI units: the step, the turn, the sonar's reach and its wire unit, the
team and the clearances of start poses and targets, the Earth radius of the local projection.

They live at the bottom of the house so that ``maps`` and the policy import no ``sitl`` module.
``sitl/params.py`` re-exports every name here beside the rest of the world's constants, so
``from sitl.params import X`` names any constant; each value is written down only here or there.
"""

import math

STEP_LENGTH_M = 2.24  # m flown per step (55 km/h)
SPEED_M_S = 55.0 / 3.6  # m/s
STEP_S = STEP_LENGTH_M / SPEED_M_S  # s of simulated time per step (~0.1466)
MAX_TURN_RAD = 20.0 * math.pi / 180.0  # rad per step, either way

SONAR_RANGE_M = 30.0  # m, each of the three rays
SONAR_RANGE_CM = 3000  # the same, in the wire unit of DISTANCE_SENSOR
SONAR_NO_HIT_CM = SONAR_RANGE_CM + 1  # current_distance when nothing is in range (max + 1)
COLLISION_DISTANCE_M = 2.0  # m, teammates closer than this during a step collide
TEAMMATE_NEARBY_M = 30.0  # m, cooperative "teammate nearby" input

START_INSET_M = 10.0  # m, default start poses sit this far in from each corner
TARGET_CLEARANCE_M = 5.0  # m, random targets keep this far from buildings and the map edge
EARTH_RADIUS_M = 6378137.0  # m, WGS-84 equatorial radius for the local projection

TEAM_SIZE = 4  # the paper's team (the default of the world key team_size)
TEAM_SIZE_MAX = 128  # MAVs in one team (memory grows with it: evolve.config bounds episodes x MAVs)
SIGNALS_MAX = 2  # signal channels a controller may have (world.signals; docs/MODEL.md, "Signals")
