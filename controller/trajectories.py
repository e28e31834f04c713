"""Pose trajectories: waypoints (position and attitude) traversed with synchronised rest-to-rest
moves, as the paper's simulations fly them (section IV), queued on a Retargetable.

Timeline from start_s: hover_start_s at rest on the first waypoint, then the moves with dwell_s
at rest between consecutive ones, then hover_end_s at rest on the last.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.reference import Retargetable
from controller.reference_parts import MotionLimits
from controller.rotations import euler_rpy_to_rot, rot_x


@dataclass(frozen=True)
class PoseTrajectory:
    positions_W_m: tuple[tuple[float, float, float], ...]      # waypoints [m; W]
    attitudes_R_WD: tuple[np.ndarray, ...]                       # (3, 3) each
    limits: MotionLimits
    hover_start_s: float = 0.0
    dwell_s: float = 0.0
    hover_end_s: float = 0.0

    def __post_init__(self) -> None:
        if not self.positions_W_m or len(self.positions_W_m) != len(self.attitudes_R_WD):
            raise ValueError("a trajectory needs one attitude per waypoint, and at least one waypoint")
        if min(self.hover_start_s, self.dwell_s, self.hover_end_s) < 0.0:
            raise ValueError("hover and dwell times must be >= 0")

    def lifted(self, height_m: float) -> PoseTrajectory:
        """The same trajectory height_m higher (z up)."""
        return PoseTrajectory(tuple((x, y, z + height_m) for x, y, z in self.positions_W_m), self.attitudes_R_WD,
                              self.limits, self.hover_start_s, self.dwell_s, self.hover_end_s)

    def reference(self, start_s: float = 0.0) -> tuple[Retargetable, list[float]]:
        """A Retargetable at rest on the first waypoint with every move queued from start_s, and
        the times it arrives at each waypoint [s]."""
        ref = Retargetable(np.array(self.positions_W_m[0]), self.attitudes_R_WD[0], self.limits)
        arrivals = [start_s]
        t = start_s + self.hover_start_s
        for i, (p, R) in enumerate(zip(self.positions_W_m[1:], self.attitudes_R_WD[1:])):
            t = ref.queue_pose(t + (self.dwell_s if i else 0.0), np.array(p), R)
            arrivals.append(t)
        return ref, arrivals

    @property
    def duration_s(self) -> float:
        return self.reference()[1][-1] + self.hover_end_s


PAPER_SIM1_ANGLE_RAD = 0.94 * math.pi
# Section IV.B, the second (corrected) list: (p_d [m; W], eta_d = [roll, pitch, yaw] [rad]).
PAPER_SIM2_VERTICES = (
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    ((0.0, 3.0, 1.0), (0.0, -math.pi / 2, 0.0)),
    ((2.0, 3.0, 1.0), (-math.pi / 4, 0.0, -math.pi / 4)),
    ((2.0, 0.0, 0.0), (-1.41, -1.08, 0.25)),
    ((0.0, 0.0, 0.0), (0.31, -1.08, 0.25)),
)
PAPER_SIM2_LIMITS = MotionLimits(v_max_mps=1.0, a_max_mps2=1.0, w_max_radps=1.0, wdot_max_radps2=0.2)


def paper_simulation_1(hover_start_s: float = 1.0, hover_end_s: float = 3.0,
                       angle_rad: float = PAPER_SIM1_ANGLE_RAD, w_max_radps: float = 1.0,
                       wdot_max_radps2: float = 0.5) -> PoseTrajectory:
    """Section IV.A: p_d = 0, R_d = R_X(theta(t)), theta: 0 -> 0.94 pi rest to rest."""
    limits = MotionLimits(v_max_mps=1.0, a_max_mps2=1.0, w_max_radps=w_max_radps, wdot_max_radps2=wdot_max_radps2)
    return PoseTrajectory(((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), (np.eye(3), rot_x(angle_rad)), limits,
                          hover_start_s=hover_start_s, hover_end_s=hover_end_s)


def paper_simulation_2(hover_start_s: float = 1.0, hover_end_s: float = 3.0, dwell_s: float = 0.0,
                       limits: MotionLimits = PAPER_SIM2_LIMITS) -> PoseTrajectory:
    """Section IV.B: the square V1..V5, R = R_Z(yaw) R_Y(pitch) R_X(roll), rest to rest."""
    return PoseTrajectory(tuple(p for p, _ in PAPER_SIM2_VERTICES),
                          tuple(euler_rpy_to_rot(*eta) for _, eta in PAPER_SIM2_VERTICES), limits,
                          hover_start_s=hover_start_s, dwell_s=dwell_s, hover_end_s=hover_end_s)
