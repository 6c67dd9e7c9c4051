"""The expert ego driver's measurable state: pose (rear axle), speed, steering, CAN-bus readings, command.

The ego is a vehicle of the traffic simulation (lane keeping on its route, IDM car-following, stops at red
lights, occupied crossings and busy junctions). Its steering is exact for a kinematic bicycle on the lane
centreline: road-wheel angle delta = atan(wheelbase * curvature), reported as a steering-wheel angle
(delta * STEER_RATIO) like nuScenes' steeranglefeedback, positive to the left.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from driveworld.sim.geometry import rigid, rot_z
from driveworld.sim.rig import EGO_CENTER_AHEAD, STEER_RATIO, WHEELBASE
from driveworld.sim.traffic import Traffic, Vehicle


@dataclass
class EgoState:
    ego2global: np.ndarray  # (4, 4) rear axle on the ground
    speed: float  # m/s
    accel: float  # longitudinal m/s^2
    yaw_rate: float  # rad/s
    steering: float  # steering-wheel angle, rad, positive left

    @property
    def yaw(self) -> float:
        return float(np.arctan2(self.ego2global[1, 0], self.ego2global[0, 0]))


def ego_state(traffic: Traffic, ego: Vehicle) -> EgoState:
    lane = traffic.town.lanes[ego.lane]
    xy_c, yaw_c, kappa = lane.pose_at(ego.s)
    yaw_c, kappa = float(yaw_c), float(kappa)
    # Rear axle behind the box centre along the current heading (sub-centimetre off the lane on curves).
    xy = xy_c - EGO_CENTER_AHEAD * np.array([np.cos(yaw_c), np.sin(yaw_c)])
    delta = float(np.arctan(WHEELBASE * kappa))
    return EgoState(rigid(rot_z(yaw_c), np.r_[xy, 0.0]), float(ego.v), float(ego.accel), float(ego.v * kappa),
                    delta * STEER_RATIO)


def driving_command(ego2global: np.ndarray, future_xy_global: np.ndarray, threshold: float = 2.0) -> int:
    """UniAD / nuScenes-planning command from the 3 s future: 0 right, 1 left, 2 straight.

    The lateral offset of the last future waypoint in the current ego frame decides (beyond +-2 m: a turn).
    """
    local = (np.c_[future_xy_global, np.zeros(len(future_xy_global))] - ego2global[:3, 3]) @ ego2global[:3, :3]
    lateral = float(local[-1, 1])
    return 1 if lateral > threshold else 0 if lateral < -threshold else 2
