"""A non-learned reference driver: curvature-preview path following with a friction-limited speed profile.

It sees only the observation vector (like any agent), knows the tyre's peak friction D, and drives near the centre
line: steer from the previewed curvature plus offset and heading feedback, speed from the friction circle of the
previewed curvature with a braking horizon. A sane, slow-but-safe baseline for the leaderboard and the tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import episode
from .params import DRIVER_LIMITS, DriverLimits, Tyre, TyreLike, Vehicle, get_tyre


@dataclass
class PathFollower:
    """``action = PathFollower(tyre=1)(obs)``; gains are fields."""

    tyre: TyreLike = 1
    vehicle: Vehicle = Vehicle()
    limits: DriverLimits = DRIVER_LIMITS
    control_period: float = 0.05  # [s] the env's control period
    half_width: float = 5.0  # [m] the road's half-width
    grip_use: float = 0.75  # [-] share of D used in corners
    brake_use: float = 0.3  # [-] share of D used to brake before a corner
    inside_offset: float = 1.5  # [m] aim this far inside in a corner (per unit of K * 10 m)
    offset_gain: float = 0.08  # [rad/m] steer per metre of offset error
    heading_gain: float = 0.8  # [rad/rad] steer per radian of velocity heading error
    drift_gain: float = 1.5  # [rad/rad] counter-steer per radian of drift
    yaw_gain: float = 0.15  # [s] steer per rad/s of yaw rate above the path's V K (catches oversteer)
    slip_limit: float = 0.1  # [-] traction control: cut the torque when a wheel's slip exceeds this
    max_brake: float = 0.12  # [m] most negative torque used (keeps the rear wheels from locking)
    speed_gain: float = 2.0  # [1/s] desired acceleration per m/s of speed error

    def __post_init__(self) -> None:
        self._tyre: Tyre = get_tyre(self.tyre)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        veh, lim, g = self.vehicle, self.limits, self.vehicle.g
        speed = float(obs[0]) * episode.SPEED_SCALE
        drift = float(obs[1])
        offset = float(obs[11]) * self.half_width
        heading = math.atan2(float(obs[14]), float(obs[15]))
        steer = float(obs[16]) * lim.max_steer
        torque = float(obs[17]) * lim.max_torque
        curv = np.asarray(obs[20:], dtype=float) / episode.CURVATURE_SCALE
        # steering: feed-forward on the curvature a little ahead, feedback on offset and velocity heading
        k_ahead = curv[1]
        target_offset = self.inside_offset * k_ahead * episode.CURVATURE_SCALE
        yaw_rate = float(obs[2]) * episode.YAW_RATE_SCALE
        steer_target = (veh.wheelbase * k_ahead - self.offset_gain * (offset - target_offset)
                        - self.heading_gain * (heading + drift) + self.drift_gain * drift
                        - self.yaw_gain * (yaw_rate - speed * curv[0]))
        steer_target = max(-lim.max_steer, min(lim.max_steer, steer_target))
        # speed: friction-limited corner speed, braking back from every previewed point
        mu = self._tyre.D
        target = 1e9
        for dist, k in zip(episode.PREVIEW_DISTANCES, curv):
            if abs(k) > 1e-9:
                v_corner = math.sqrt(self.grip_use * mu * g / abs(k))
                target = min(target, math.sqrt(v_corner**2 + 2 * self.brake_use * mu * g * dist))
        accel = self.speed_gain * (target - speed)
        # brake less while cornering: the light rear axle saturates under combined braking and cornering
        max_brake = self.max_brake * max(0.2, 1.0 - abs(curv[0]) * episode.CURVATURE_SCALE)
        torque_target = max(accel * veh.wheel_radius / g, -max_brake)
        slip = max(float(obs[3]), float(obs[4]))
        if slip > self.slip_limit:  # traction control: back off in proportion to the excess slip
            torque_target = min(torque_target, torque * (1.0 - 5.0 * (slip - self.slip_limit)))
        dt = self.control_period
        a_steer = (steer_target - steer) / (lim.max_steer_rate * dt)
        a_torque = (torque_target - torque) / (lim.max_torque_rate * dt)
        return np.clip(np.array([a_steer, a_torque], dtype=np.float32), -1.0, 1.0)

