"""Tool orientation and joints for every extrusion point (pipeline steps 3 and 4).

The stage is a package whose modules follow the data one way:

    runs -> axis -> spin (and branch) -> joints -> repair -> classify

- axis: the tool z axis per point: the wanted axis d* = -n, smoothed per mm of path inside the
  tilt cone (a banded solve; a sparse QP with the cone as a hard constraint, OSQP, on the runs
  that reach the cone);
- spin: closed-form IK over a sweep of spins at stations along each run, one IK branch per run,
  the spin path by a Viterbi programme;
- joints: IK at every point on the run's branch, continuous along the run, inside the limits;
- repair: the joint-space CasADi/IPOPT problem on windows of every point still below a margin;
- classify: the binding constraint of every point that stays infeasible.

`search` drives these per failing run through further strategies (other branches, stricter
axes, the baselines, run splits) and `plan` puts it together (`plan_orientation`).
"""
from .options import METHODS, OrientOptions, OrientReport
from .place import part_bottom_z_mm, place
from .plan import plan_orientation

__all__ = ["METHODS", "OrientOptions", "OrientReport", "part_bottom_z_mm", "place",
           "plan_orientation"]
