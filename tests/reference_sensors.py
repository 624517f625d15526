"""The oracle's sensor impairments: docs/MODEL.md "Sensor impairments" written again in plain Python.

Part of the plain-Python reference world (``tests/reference_world.py``, which calls it from
``RefEpisode.observe``): the same rule as ``sitl/sensors.py``, sharing no code with it (its
uniforms come from the oracle's own ``uniform01``), so the fast world's draws are checked against
a second reading of MODEL.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sitl.params import SONAR_NO_HIT_CM, SONAR_RANGE_CM

GPS_A, GPS_B, COMPASS_A, COMPASS_B = 2, 3, 4, 5  # MODEL.md's streams
SONAR_A, SONAR_B, SONAR_DROP = 8, 12, 16  # + sensor (0 left, 1 front, 2 right)


@dataclass(frozen=True)
class RefSensors:
    """The five impairment keys (MODEL.md units); all 0: every reading exact."""

    gps_noise_m: float = 0.0
    gps_quantum_m: float = 0.0
    compass_noise_deg: float = 0.0
    sonar_noise_cm: float = 0.0
    sonar_dropout_p: float = 0.0

    def _normal(self, uniform01, seed, k, i, a, b) -> float:
        u1 = uniform01(seed, k, i, a)
        u2 = uniform01(seed, k, i, b)
        r = math.sqrt(-2.0 * math.log(1.0 - u1))
        return r * math.cos(2.0 * math.pi * u2), r * math.sin(2.0 * math.pi * u2)

    def gps(self, uniform01, seed, k, i, x, y) -> tuple[float, float]:
        if self.gps_noise_m > 0.0:
            z1, z2 = self._normal(uniform01, seed, k, i, GPS_A, GPS_B)
            x, y = x + self.gps_noise_m * z1, y + self.gps_noise_m * z2
        q = self.gps_quantum_m
        if q > 0.0:
            x, y = q * math.floor(x / q + 0.5), q * math.floor(y / q + 0.5)
        return x, y

    def compass(self, uniform01, seed, k, i, psi) -> float:
        if self.compass_noise_deg <= 0.0:
            return psi
        z1, _ = self._normal(uniform01, seed, k, i, COMPASS_A, COMPASS_B)
        h = psi + (self.compass_noise_deg * (math.pi / 180.0)) * z1
        h = h - 2.0 * math.pi * math.floor(h / (2.0 * math.pi))
        return 0.0 if h >= 2.0 * math.pi else h

    def sonar(self, uniform01, seed, k, i, s, rc) -> int:
        if self.sonar_noise_cm > 0.0 and rc <= SONAR_RANGE_CM:
            z1, _ = self._normal(uniform01, seed, k, i, SONAR_A + s, SONAR_B + s)
            rc = min(max(rc + math.floor(self.sonar_noise_cm * z1 + 0.5), 0), SONAR_RANGE_CM)
        if self.sonar_dropout_p > 0.0 and uniform01(seed, k, i, SONAR_DROP + s) < self.sonar_dropout_p:
            rc = SONAR_NO_HIT_CM
        return rc
