"""Point-mass multicopter kinematics in a local north-east-down frame centred on home.

The vehicle is a point with a velocity; a position (or velocity) set-point is tracked
with a trapezoidal profile: the commanded speed never exceeds the horizontal / vertical
maxima, never exceeds what the acceleration limit can still brake to zero at the
target (``sqrt(2 a d)``), and the velocity changes by at most ``accel * dt`` a step.
Attitude is derived from the acceleration (a multicopter tilts to accelerate).
All units SI: metres, seconds, radians; NED: ``d`` is positive downwards.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

EARTH_RADIUS_M = 6378137.0
GRAVITY = 9.80665
MAX_TILT_RAD = math.radians(30.0)
YAW_RATE_RAD_S = math.radians(90.0)


@dataclass(frozen=True)
class LocalFrame:
    """Tangent-plane projection around a reference point (home); good to a few km."""

    lat0: float
    lon0: float
    alt0: float  # metres AMSL of the ground at home

    def to_ne(self, lat: float, lon: float) -> tuple[float, float]:
        """(lat, lon) in degrees -> (north, east) metres from the reference."""
        north = math.radians(lat - self.lat0) * EARTH_RADIUS_M
        east = math.radians(lon - self.lon0) * EARTH_RADIUS_M * math.cos(math.radians(self.lat0))
        return north, east

    def to_latlon(self, north: float, east: float) -> tuple[float, float]:
        """(north, east) metres from the reference -> (lat, lon) degrees."""
        lat = self.lat0 + math.degrees(north / EARTH_RADIUS_M)
        lon = self.lon0 + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(self.lat0))))
        return lat, lon


@dataclass
class Limits:
    """Speed and acceleration limits (m/s, m/s^2); ArduCopter's WPNAV_* defaults."""

    speed_xy: float = 5.0
    speed_up: float = 2.5
    speed_down: float = 1.5
    accel_xy: float = 2.5
    accel_z: float = 2.5


def _approach_speed(dist: float, vmax: float, accel: float, dt: float) -> float:
    """Speed towards a target `dist` away: capped by vmax, the braking curve and one step."""
    return min(vmax, math.sqrt(2.0 * accel * dist), dist / dt) if dist > 1e-6 else 0.0


@dataclass
class PointMass:
    """Position (n, e, d) and velocity (vn, ve, vd) in the local NED frame, plus attitude."""

    n: float = 0.0
    e: float = 0.0
    d: float = 0.0
    vn: float = 0.0
    ve: float = 0.0
    vd: float = 0.0
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    yaw_rate: float = 0.0

    def distance_xy(self, n: float, e: float) -> float:
        return math.hypot(n - self.n, e - self.e)

    def step(
        self,
        dt: float,
        limits: Limits,
        target: tuple[float, float, float] | None = None,
        velocity: tuple[float, float, float] | None = None,
        on_ground: bool = False,
    ) -> None:
        """Advance by dt seconds towards a position `target` (n, e, d) or a `velocity`.

        With neither the vehicle brakes to a stop. `on_ground` pins it to the ground
        (no horizontal motion, no descent below d = 0).
        """
        if dt <= 0.0:
            return
        # desired velocity
        if target is not None:
            tn, te, td = target
            dn, de = tn - self.n, te - self.e
            dist = math.hypot(dn, de)
            sxy = _approach_speed(dist, limits.speed_xy, limits.accel_xy, dt)
            wn, we = (dn / dist * sxy, de / dist * sxy) if dist > 1e-6 else (0.0, 0.0)
            dz = td - self.d
            vz_max = limits.speed_down if dz > 0 else limits.speed_up
            wd = math.copysign(_approach_speed(abs(dz), vz_max, limits.accel_z, dt), dz)
        elif velocity is not None:
            wn, we, wd = velocity
            s = math.hypot(wn, we)
            if s > limits.speed_xy:
                wn, we = wn / s * limits.speed_xy, we / s * limits.speed_xy
            wd = max(-limits.speed_up, min(limits.speed_down, wd))
        else:
            wn = we = wd = 0.0
        if on_ground:
            wn = we = 0.0
            wd = min(wd, 0.0)
        # acceleration-limited velocity change
        an, ae = wn - self.vn, we - self.ve
        a_xy = math.hypot(an, ae)
        max_dv = limits.accel_xy * dt
        if a_xy > max_dv:
            an, ae = an / a_xy * max_dv, ae / a_xy * max_dv
        ad = max(-limits.accel_z * dt, min(limits.accel_z * dt, wd - self.vd))
        self.vn += an
        self.ve += ae
        self.vd += ad
        self.n += self.vn * dt
        self.e += self.ve * dt
        self.d += self.vd * dt
        if self.d > 0.0:  # the ground
            self.d = 0.0
            self.vd = min(self.vd, 0.0)
        if on_ground:
            self.vn = self.ve = 0.0
        self._attitude(an / dt, ae / dt, dt)

    def _attitude(self, acc_n: float, acc_e: float, dt: float) -> None:
        speed = math.hypot(self.vn, self.ve)
        old = self.yaw
        if speed > 0.5:  # face the direction of travel, at a bounded yaw rate
            err = math.remainder(math.atan2(self.ve, self.vn) - self.yaw, math.tau)
            step = max(-YAW_RATE_RAD_S * dt, min(YAW_RATE_RAD_S * dt, err))
            self.yaw = math.remainder(self.yaw + step, math.tau)
        self.yaw_rate = math.remainder(self.yaw - old, math.tau) / dt
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        fwd = acc_n * c + acc_e * s
        right = -acc_n * s + acc_e * c
        self.pitch = max(-MAX_TILT_RAD, min(MAX_TILT_RAD, -math.atan2(fwd, GRAVITY)))
        self.roll = max(-MAX_TILT_RAD, min(MAX_TILT_RAD, math.atan2(right, GRAVITY)))
