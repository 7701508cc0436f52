"""Collision-aware printing: tool shapes, the part as it grows, clearance and avoidance.

The stage runs after orientation (`check_and_avoid`) and again over the timed trajectory
(`final_clearance`); it is a pure function over `Trajectory` and the cell.
"""
from .clearance import Clearance, ToolShapes, clearance
from .grid import BeadGrid, build_grid
from .part import Beads, bead_samples
from .shapes import Primitive, parse_collision, without_tip
from .stage import (CollisionOptions, CollisionReport, check_and_avoid, final_clearance,
                    summarise, tool_shapes)

__all__ = ["Beads", "Clearance", "CollisionOptions", "CollisionReport", "Primitive",
           "BeadGrid", "build_grid", "ToolShapes", "bead_samples", "check_and_avoid", "clearance",
           "final_clearance", "parse_collision", "summarise", "tool_shapes", "without_tip"]
