"""Trajectory: what the robot executes, one row per target, in the wobj (bed) frame.

The orient stage fills poses and joints for the extrusion points; the timing stage inserts travel
rows and fills `t_s`, `v_m_s` and `e_rate_mm_s`; the exporters read it. Internal units are SI
(m, rad, s); `e_*` are filament millimetres as in the G-code. Row i's segment arrives at point i
from point i-1.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

# reasons a target cannot be executed, stored as codes in `Trajectory.unreachable`
REACH_OK = 0
REACH_POSITION = 1      # the TCP point is out of the robot's reach for every tool axis
REACH_TILT = 2          # reachable only with the tool axis outside the --max-tilt cone
REACH_JOINT_LIMIT = 3   # some joint limit (with margin) binds; JOINT_LIMIT_CODE[j] says which
REACH_WRIST = 4         # reachable only with |q5| under the wrist margin
REACH_BRANCH = 5        # the run's IK branch has no solution here (another branch has)
REACH_COLLISION = 6     # every orientation that reaches it collides
REACH_JOINT = 7         # codes 7..12: joint limit J1..J6 (the joint that actually fails)
REACH_REASONS = ("ok", "out of reach", "tilt limit", "joint limit", "wrist singularity",
                 "branch change inside run", "collision") + tuple(
                     f"joint limit J{j}" for j in range(1, 7))


def joint_limit_code(joint: np.ndarray) -> np.ndarray:
    """REACH_* code of a failing joint index (0..5)."""
    return (REACH_JOINT + np.asarray(joint)).astype(np.int8)


@dataclass(frozen=True)
class Trajectory:
    xyz_m: np.ndarray          # (M, 3) TCP position in the wobj frame
    quat_wxyz: np.ndarray      # (M, 4) tool orientation in the wobj frame (unit, w first)
    normal: np.ndarray         # (M, 3) surface normal in the wobj frame (unit, away from part)
    tilt_deg: np.ndarray       # (M,) angle between tool z and -wobj z
    q_rad: np.ndarray          # (M, 6) robot joints
    extrude: np.ndarray        # (M,) bool: the segment arriving here deposits material
    layer: np.ndarray          # (M,) int32
    run: np.ndarray            # (M,) int32: extrusion run of the segment arriving here, -1 travel
    feed_m_s: np.ndarray       # (M,) commanded TCP speed of the segment arriving here
    e_per_m: np.ndarray        # (M,) filament mm per metre of path of the segment arriving here
    source_row: np.ndarray     # (M,) int64 Toolpath row, -1 for rows the planner inserted
    branch: np.ndarray         # (M,) int8 IK branch (0..7) of q_rad
    unreachable: np.ndarray    # (M,) int8 REACH_* code, 0 where the target is fine
    t_s: np.ndarray | None = None          # (M,) time at the target, strictly increasing
    v_m_s: np.ndarray | None = None        # (M,) TCP speed at the target
    e_rate_mm_s: np.ndarray | None = None  # (M,) filament feed rate on the arriving segment
    dwell_s: np.ndarray | None = None      # (M,) G4 wait ending at this standstill row (copy of the row before)
    # (M,) speed the move arriving here may enter and leave at, above its feed (a short move the
    # reduction slowed to last the minimum: its feed is then its mean speed, and it dips below
    # it in its middle as the TCP's acceleration allows); None or <= feed: the feed throughout
    feed_end_m_s: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.xyz_m.shape[0])

    @property
    def timed(self) -> bool:
        return self.t_s is not None

    def with_timing(self, **changes) -> "Trajectory":
        return replace(self, **changes)

    def take(self, idx) -> "Trajectory":
        """The rows `idx` (indices, repeats allowed, or a mask) with every per-row field, the
        timing fields and `dwell_s` included where they are set."""
        return replace(self, **{f.name: np.asarray(getattr(self, f.name))[idx]
                                for f in fields(self) if getattr(self, f.name) is not None})
