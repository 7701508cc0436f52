"""Robot kinematics: the pinocchio model from models/robots, closed-form OPW FK/IK, Jacobians,
ABB confdata and singularity margins.

Conventions
-----------
- Joint vectors q are (N, 6) in rad (a single (6,) vector is accepted and gives unbatched output).
- Poses are 4x4 homogeneous matrices of tool0 (the flange) in the robot base frame, metres.
- OPW angles: theta = sign * q - offset (ABB: theta3 = q3 + 90 deg), Brandstoetter et al. 2014.
- IK branch index (0..7) = 4*shoulder + 2*elbow + wrist, with
    shoulder = 1 when the wrist centre is behind axis 1 (the arm reaches over its back),
    elbow    = 1 when the wrist centre is behind the lower arm (wrap(theta3 + atan2(a2, c3)) < 0),
    wrist    = 1 for the flipped wrist (theta5 < 0; q5 < 0 on ABB robots).
  For ABB robots (all signs +1, no offset on axis 5) the branch index equals the RAPID cfx value.
"""
from __future__ import annotations

import importlib.resources
import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from .errors import InputError

_ROBOTS_PACKAGE = "planner.models.robots"
DEFAULT_ROBOT = "irb4600_60_205"
_TWO_PI = 2.0 * math.pi
_ACOS_TOL = 1e-10   # acos arguments this far beyond +-1 are rounding, not out of reach
_BLOCK = 8192       # poses per block in fk / ik: temporaries stay in cache


# ---- the robot ---------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Robot:
    name: str
    title: str
    a1: float
    a2: float
    b: float
    c1: float
    c2: float
    c3: float
    c4: float
    offsets: np.ndarray      # (6,) rad, theta = sign * q - offset
    signs: np.ndarray        # (6,) +-1
    lower_rad: np.ndarray    # (6,)
    upper_rad: np.ndarray    # (6,)
    vel_rad_s: np.ndarray    # (6,)
    acc_rad_s2: np.ndarray   # (6,)
    urdf: str                # path of the URDF the model was read from
    link_radius_m: tuple = ()   # collision capsules: upper arm, forearm, wrist (<nps_links>)
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def elbow_offset_rad(self) -> float:
        """atan2(a2, c3): the elbow singularity is at theta3 = -this (q3 = -90 deg - this)."""
        return math.atan2(self.a2, self.c3)

    def pin_model(self):
        """The pinocchio model of the URDF (built once)."""
        if "model" not in self._cache:
            import pinocchio as pin
            model = pin.buildModelFromUrdf(self.urdf)
            self._cache["model"] = model
            self._cache["tool0"] = model.getFrameId("tool0")
        return self._cache["model"]

    def pin_data(self):
        if "data" not in self._cache:
            self._cache["data"] = self.pin_model().createData()
        return self._cache["data"]

    def tool0_frame_id(self) -> int:
        self.pin_model()
        return self._cache["tool0"]

    def with_acc(self, acc_rad_s2) -> "Robot":
        """A copy with other joint accelerations (cells configure them)."""
        acc = np.asarray(acc_rad_s2, dtype=float).reshape(6)
        return Robot(**{**{k: getattr(self, k) for k in _FIELDS}, "acc_rad_s2": acc})


_FIELDS = ("name", "title", "a1", "a2", "b", "c1", "c2", "c3", "c4", "offsets", "signs",
           "lower_rad", "upper_rad", "vel_rad_s", "acc_rad_s2", "urdf", "link_radius_m")


def _key(name: str) -> str:
    return re.sub(r"[^0-9a-z]", "", name.lower())


def list_robots() -> list[str]:
    """Names of the packaged robot models."""
    root = importlib.resources.files(_ROBOTS_PACKAGE)
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".urdf"))


def load_robot(name: str | None = None) -> Robot:
    """A packaged robot by name ('irb4600_60_205', 'IRB 4600-60/2.05', or a unique prefix such as
    'irb4600'); None = the default robot. Unknown names raise InputError listing the known ones."""
    known = list_robots()
    if name is None:
        name = DEFAULT_ROBOT
    key = _key(name)
    exact = [n for n in known if _key(n) == key]
    hits = exact or [n for n in known if key and _key(n).startswith(key)]
    if len(hits) != 1:
        what = "ambiguous" if hits else "unknown"
        raise InputError(f"{what} robot '{name}' (known: {', '.join(known)})")
    return _load_robot(hits[0])


@lru_cache(maxsize=None)
def _load_robot(name: str) -> Robot:
    path = importlib.resources.files(_ROBOTS_PACKAGE) / f"{name}.urdf"
    return robot_from_urdf(str(path))


def robot_from_urdf(path: str) -> Robot:
    """Read a URDF written by models/make_urdfs.py (OPW parameters in its <nps_opw> element)."""
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as e:
        raise InputError(f"cannot read robot model: {e}", path) from None
    opw = root.find("nps_opw")
    if opw is None:
        raise InputError("not an nps robot model (no <nps_opw> element)", path)
    joints = {j.get("name"): j for j in root.findall("joint")}
    try:
        lims = [joints[f"joint_{i}"].find("limit") for i in range(1, 7)]
        lower = np.array([float(x.get("lower")) for x in lims])
        upper = np.array([float(x.get("upper")) for x in lims])
        vel = np.array([float(x.get("velocity")) for x in lims])
        par = {k: float(opw.get(k)) for k in ("a1", "a2", "b", "c1", "c2", "c3", "c4")}
        offsets = np.radians([float(v) for v in opw.get("offsets_deg").split()])
        signs = np.array([float(v) for v in opw.get("signs").split()])
        acc = np.radians([float(v) for v in opw.get("acc_deg_s2").split()])
    except (KeyError, AttributeError, TypeError, ValueError) as e:
        raise InputError(f"incomplete robot model: {e!r}", path) from None
    links = root.find("nps_links")
    try:
        radii = tuple(float(v) for v in links.get("radius_m").split()) if links is not None \
            else ()
    except (AttributeError, ValueError) as e:
        raise InputError(f"robot model: bad <nps_links radius_m>: {e!r}", path) from None
    if radii and (len(radii) != 3 or min(radii) <= 0):
        raise InputError("robot model: <nps_links radius_m> needs 3 positive radii "
                         "(upper arm, forearm, wrist)", path)
    if not (offsets.shape == signs.shape == acc.shape == (6,)):
        raise InputError("robot model: offsets_deg, signs and acc_deg_s2 need 6 values each", path)
    for a in (offsets, signs, lower, upper, vel, acc):
        a.setflags(write=False)
    return Robot(name=root.get("name"), title=opw.get("title", root.get("name")), **par,
                 offsets=offsets, signs=signs, lower_rad=lower, upper_rad=upper, vel_rad_s=vel,
                 acc_rad_s2=acc, urdf=path, link_radius_m=radii)


# ---- small helpers -----------------------------------------------------------------------------

def _batch_q(q) -> tuple[np.ndarray, bool]:
    q = np.asarray(q, dtype=float)
    single = q.ndim == 1
    q = q.reshape(-1, 6)
    return q, single


def _batch_T(T) -> tuple[np.ndarray, bool]:
    T = np.asarray(T, dtype=float)
    single = T.ndim == 2
    return T.reshape(-1, 4, 4), single


def wrap_angle(x):
    """Angle(s) wrapped to [-pi, pi)."""
    return x - _TWO_PI * np.floor((x + math.pi) * (1.0 / _TWO_PI))


def _theta(robot: Robot, q: np.ndarray) -> np.ndarray:
    return q * robot.signs - robot.offsets


def _to_q(robot: Robot, j: int, theta: np.ndarray) -> np.ndarray:
    """OPW angle of joint j -> joint angle wrapped to [-pi, pi) (in place on a temporary)."""
    x = theta + robot.offsets[j]
    if robot.signs[j] < 0:
        np.negative(x, out=x)
    # x - 2 pi floor((x + pi) / 2 pi), in place (np.mod is several times slower)
    k = x + math.pi
    k *= 1.0 / _TWO_PI
    np.floor(k, out=k)
    k *= _TWO_PI
    x -= k
    return x


def quat_to_matrix(quat_wxyz) -> np.ndarray:
    """(..., 4) quaternions w, x, y, z (normalised here) -> (..., 3, 3) rotation matrices."""
    q = np.asarray(quat_wxyz, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat(R) -> np.ndarray:
    """(..., 3, 3) rotation matrices (or 4x4 poses) -> (..., 4) unit quaternions w, x, y, z with
    w >= 0 (the sign ABB controllers print). Shepperd's method: each matrix uses the largest of
    the four pivots, computed with masks instead of gathers (a million poses a second)."""
    R = np.asarray(R, dtype=float)[..., :3, :3]
    shape = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    tr = m00 + m11 + m22
    out = np.empty((len(R), 4))
    k = np.argmax(np.stack([tr, m00, m11, m22], axis=1), axis=1)
    for c in range(4):
        sel = np.flatnonzero(k == c)
        if not len(sel):
            continue
        r = R[sel]
        if c == 0:
            s = 2.0 * np.sqrt(np.maximum(1.0 + tr[sel], 1e-300))
            q = (0.25 * s, (r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s,
                 (r[:, 1, 0] - r[:, 0, 1]) / s)
        elif c == 1:
            s = 2.0 * np.sqrt(np.maximum(1.0 + m00[sel] - m11[sel] - m22[sel], 1e-300))
            q = ((r[:, 2, 1] - r[:, 1, 2]) / s, 0.25 * s, (r[:, 0, 1] + r[:, 1, 0]) / s,
                 (r[:, 0, 2] + r[:, 2, 0]) / s)
        elif c == 2:
            s = 2.0 * np.sqrt(np.maximum(1.0 - m00[sel] + m11[sel] - m22[sel], 1e-300))
            q = ((r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 0, 1] + r[:, 1, 0]) / s, 0.25 * s,
                 (r[:, 1, 2] + r[:, 2, 1]) / s)
        else:
            s = 2.0 * np.sqrt(np.maximum(1.0 - m00[sel] - m11[sel] + m22[sel], 1e-300))
            q = ((r[:, 1, 0] - r[:, 0, 1]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s,
                 (r[:, 1, 2] + r[:, 2, 1]) / s, 0.25 * s)
        for j in range(4):
            out[sel, j] = q[j]
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    out[out[:, 0] < 0] *= -1.0
    return out.reshape(shape + (4,))


def slerp(q0: np.ndarray, q1: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Unit quaternions (rows, w x y z) from q0 to q1 at fraction f, along the shorter arc: how
    a controller interpolates the orientation of a linear move."""
    d = np.einsum("ij,ij->i", q0, q1)
    q1 = np.where(d[:, None] < 0, -q1, q1)
    om = np.arccos(np.clip(np.abs(d), 0.0, 1.0))
    so = np.sin(om)
    small = so < 1e-6
    a = np.where(small, 1.0 - f, np.sin((1.0 - f) * om) / np.where(small, 1.0, so))
    b = np.where(small, f, np.sin(f * om) / np.where(small, 1.0, so))
    q = a[:, None] * q0 + b[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def pose_matrix(position_m, quat_wxyz) -> np.ndarray:
    """(..., 3) positions and (..., 4) quaternions -> (..., 4, 4) poses."""
    p = np.asarray(position_m, dtype=float)
    R = quat_to_matrix(quat_wxyz)
    T = np.zeros(np.broadcast_shapes(p.shape[:-1], R.shape[:-2]) + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def inv_pose(T) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms."""
    T = np.asarray(T, dtype=float)
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def _rot(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(N,) angles about a fixed unit axis -> (N, 3, 3) (Rodrigues)."""
    x, y, z = axis
    c, s = np.cos(angle), np.sin(angle)
    C = 1 - c
    R = np.empty(angle.shape + (3, 3))
    R[..., 0, 0] = c + x * x * C
    R[..., 0, 1] = x * y * C - z * s
    R[..., 0, 2] = x * z * C + y * s
    R[..., 1, 0] = y * x * C + z * s
    R[..., 1, 1] = c + y * y * C
    R[..., 1, 2] = y * z * C - x * s
    R[..., 2, 0] = z * x * C - y * s
    R[..., 2, 1] = z * y * C + x * s
    R[..., 2, 2] = c + z * z * C
    return R


# ---- forward kinematics ------------------------------------------------------------------------

def fk(robot: Robot, q) -> np.ndarray:
    """tool0 in the base frame, closed-form OPW, vectorised: (N, 6) rad -> (N, 4, 4) m."""
    q, single = _batch_q(q)
    T = _in_blocks(_fk_block, robot, q, np.empty((q.shape[0], 4, 4)))
    return T[0] if single else T


def _in_blocks(block_fn, robot: Robot, x: np.ndarray, out: np.ndarray) -> np.ndarray:
    """block_fn(robot, x_block, out_block) over blocks of _BLOCK rows: the temporaries stay in
    cache (and out of fresh, page-faulting allocations)."""
    for s in range(0, x.shape[0], _BLOCK):
        block_fn(robot, x[s:s + _BLOCK], out[s:s + _BLOCK])
    return out


def _fk_block(robot: Robot, q: np.ndarray, T: np.ndarray) -> None:
    th = _theta(robot, q)
    c = np.cos(th)
    s = np.sin(th)
    c1, s1 = c[:, 0], s[:, 0]
    c23, s23 = np.cos(th[:, 1] + th[:, 2]), np.sin(th[:, 1] + th[:, 2])
    c4, s4, c5, s5, c6, s6 = c[:, 3], s[:, 3], c[:, 4], s[:, 4], c[:, 5], s[:, 5]
    psi3 = math.atan2(robot.a2, robot.c3)
    k = math.hypot(robot.a2, robot.c3)
    arm = th[:, 1] + th[:, 2] + psi3
    r = robot.c2 * s[:, 1] + k * np.sin(arm) + robot.a1   # wrist centre, in the axis-1 plane
    h = robot.c2 * c[:, 1] + k * np.cos(arm) + robot.c1
    # R_0c = Rz(t1) Ry(t2 + t3), R_ce = Rz(t4) Ry(t5) Rz(t6)
    Rc = np.empty((q.shape[0], 3, 3))
    Rc[:, 0, 0], Rc[:, 0, 1], Rc[:, 0, 2] = c1 * c23, -s1, c1 * s23
    Rc[:, 1, 0], Rc[:, 1, 1], Rc[:, 1, 2] = s1 * c23, c1, s1 * s23
    Rc[:, 2, 0], Rc[:, 2, 1], Rc[:, 2, 2] = -s23, 0.0, c23
    Rw = np.empty_like(Rc)
    Rw[:, 0, 0] = c4 * c5 * c6 - s4 * s6
    Rw[:, 0, 1] = -c4 * c5 * s6 - s4 * c6
    Rw[:, 0, 2] = c4 * s5
    Rw[:, 1, 0] = s4 * c5 * c6 + c4 * s6
    Rw[:, 1, 1] = -s4 * c5 * s6 + c4 * c6
    Rw[:, 1, 2] = s4 * s5
    Rw[:, 2, 0] = -s5 * c6
    Rw[:, 2, 1] = s5 * s6
    Rw[:, 2, 2] = c5
    T[:, 3, :3] = 0.0
    T[:, :3, :3] = Rc @ Rw
    T[:, 0, 3] = r * c1 - robot.b * s1
    T[:, 1, 3] = r * s1 + robot.b * c1
    T[:, 2, 3] = h
    T[:, :3, 3] += robot.c4 * T[:, :3, 2]
    T[:, 3, 3] = 1.0


def fk_pin(robot: Robot, q) -> np.ndarray:
    """tool0 in the base frame with pinocchio (the reference for fk; a loop over poses)."""
    import pinocchio as pin
    q, single = _batch_q(q)
    model, data, fid = robot.pin_model(), robot.pin_data(), robot.tool0_frame_id()
    out = np.empty((q.shape[0], 4, 4))
    for i, qi in enumerate(q):
        pin.forwardKinematics(model, data, qi)
        pin.updateFramePlacements(model, data)
        out[i] = data.oMf[fid].homogeneous
    return out[0] if single else out


def chain(robot: Robot) -> list[tuple[np.ndarray, np.ndarray]]:
    """The six joints as (placement 4x4 in the parent joint frame, unit axis (3,)), read from the
    pinocchio model: tool0 = prod_i placement_i * Rot(axis_i, q_i) * tool0_placement(robot)."""
    model = robot.pin_model()
    out = []
    for i in range(1, model.njoints):
        j = model.joints[i]
        kind = j.shortname()
        if kind in ("JointModelRX", "JointModelRY", "JointModelRZ"):
            axis = np.eye(3)["XYZ".index(kind[-1])]
        elif kind == "JointModelRevoluteUnaligned":
            axis = np.asarray(j.extract().axis, dtype=float)
        else:
            raise InputError(f"joint {model.names[i]} is {kind}, not revolute", robot.urdf)
        out.append((np.array(model.jointPlacements[i].homogeneous), axis))
    if len(out) != 6:
        raise InputError(f"robot model has {len(out)} joints, not 6", robot.urdf)
    return out


def tool0_placement(robot: Robot) -> np.ndarray:
    """tool0 in the frame of joint 6 (4x4), the last factor of the chain product."""
    model = robot.pin_model()
    return np.array(model.frames[robot.tool0_frame_id()].placement.homogeneous)


def joint_frames(robot: Robot, q) -> np.ndarray:
    """Vectorised chain product: (N, 7, 4, 4) frames of joints 1..6 (after their rotation) and
    tool0, in the base frame."""
    q, _ = _batch_q(q)
    links = robot._cache.get("chain")
    if links is None:
        links = robot._cache["chain"] = (chain(robot), tool0_placement(robot))
    joints, flange = links
    n = q.shape[0]
    out = np.zeros((n, 7, 4, 4))
    out[:, :, 3, 3] = 1.0
    R = np.broadcast_to(np.eye(3), (n, 3, 3))
    p = np.zeros((n, 3))

    def times(A, B):        # (n, 3, 3) @ (3, 3) as one product (a batched matmul is slower)
        return (A.reshape(-1, 3) @ B).reshape(A.shape)
    for i, (M, axis) in enumerate(joints):
        p = p + R @ M[:3, 3]
        R = times(R, M[:3, :3])
        # R Rot(axis, q) = R + sin q (R K) + (1 - cos q) (R K^2), K the axis' cross matrix
        x, y, z = axis
        K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
        c, s_ = np.cos(q[:, i])[:, None, None], np.sin(q[:, i])[:, None, None]
        R = R + s_ * times(R, K) + (1.0 - c) * times(R, K @ K)
        out[:, i, :3, :3], out[:, i, :3, 3] = R, p
    out[:, 6, :3, :3] = times(R, flange[:3, :3])
    out[:, 6, :3, 3] = p + R @ flange[:3, 3]
    return out


# ---- Jacobians ---------------------------------------------------------------------------------

def jacobian(robot: Robot, q) -> np.ndarray:
    """tool0 Jacobian, LOCAL_WORLD_ALIGNED (rows: linear then angular velocity in base axes),
    with pinocchio: (N, 6) -> (N, 6, 6). A loop over poses; jacobian_np is the vectorised one."""
    import pinocchio as pin
    q, single = _batch_q(q)
    model, data, fid = robot.pin_model(), robot.pin_data(), robot.tool0_frame_id()
    out = np.empty((q.shape[0], 6, 6))
    for i, qi in enumerate(q):
        pin.computeJointJacobians(model, data, qi)
        pin.updateFramePlacements(model, data)
        out[i] = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    return out[0] if single else out


def jacobian_np(robot: Robot, q) -> np.ndarray:
    """The same Jacobian, vectorised numpy: (N, 6) -> (N, 6, 6)."""
    qb, single = _batch_q(q)
    F = joint_frames(robot, qb)
    axes = np.stack([a for _, a in robot._cache["chain"][0]])            # (6, 3) local axes
    z = np.einsum("nkij,kj->nki", F[:, :6, :3, :3], axes)                  # world axes
    p = F[:, :6, :3, 3]
    pe = F[:, 6, :3, 3]
    J = np.empty((qb.shape[0], 6, 6))
    J[:, :3, :] = np.swapaxes(np.cross(z, pe[:, None, :] - p), 1, 2)
    J[:, 3:, :] = np.swapaxes(z, 1, 2)
    return J[0] if single else J


# ---- inverse kinematics ------------------------------------------------------------------------

def _acos(x: np.ndarray) -> np.ndarray:
    x = np.where(np.abs(x) <= 1 + _ACOS_TOL, np.clip(x, -1.0, 1.0), np.nan)
    return np.arccos(x)


def ik(robot: Robot, T) -> np.ndarray:
    """Closed-form OPW inverse kinematics of tool0 poses: (N, 4, 4) -> (N, 8, 6) rad, indexed by
    branch (see the module doc), NaN where a branch has no solution. Joints wrapped to [-pi, pi);
    ik_in_limits picks the +-360 deg equivalents."""
    Tb, single = _batch_T(T)
    out = _in_blocks(_ik_block, robot, Tb, np.empty((Tb.shape[0], 8, 6)))
    return out[0] if single else out


def _ik_block(robot: Robot, Tb: np.ndarray, out: np.ndarray) -> None:
    a1, a2, b, c1, c2, c3, c4 = (robot.a1, robot.a2, robot.b, robot.c1, robot.c2, robot.c3,
                                 robot.c4)
    R = Tb[:, :3, :3]
    C = Tb[:, :3, 3] - c4 * R[:, :, 2]                       # wrist centre
    cx, cy, cz = C[:, 0], C[:, 1], C[:, 2]
    with np.errstate(invalid="ignore"):
        nx1 = np.sqrt(cx * cx + cy * cy - b * b) - a1
        t1 = np.arctan2(cy, cx)
        t2 = np.arctan2(b, nx1 + a1)
        dz = cz - c1
        s1_2 = nx1 * nx1 + dz * dz
        nx2 = nx1 + 2 * a1
        s2_2 = nx2 * nx2 + dz * dz
        kap2 = a2 * a2 + c3 * c3
        s1, s2 = np.sqrt(s1_2), np.sqrt(s2_2)
        g1 = _acos((s1_2 + c2 * c2 - kap2) / (2 * s1 * c2))
        g2 = _acos((s2_2 + c2 * c2 - kap2) / (2 * s2 * c2))
        h1 = np.arctan2(nx1, dz)
        h2 = np.arctan2(nx2, dz)
        den = 2 * c2 * math.sqrt(kap2)
        e1 = _acos((s1_2 - c2 * c2 - kap2) / den)
        e2 = _acos((s2_2 - c2 * c2 - kap2) / den)
    psi3 = math.atan2(a2, c3)
    n = Tb.shape[0]
    # arm solutions k = 2*shoulder + elbow
    th1 = np.stack([t1 - t2, t1 - t2, t1 + t2 - math.pi, t1 + t2 - math.pi], axis=1)
    th2 = np.stack([h1 - g1, h1 + g1, -h2 - g2, -h2 + g2], axis=1)
    th3 = np.stack([e1 - psi3, -e1 - psi3, e2 - psi3, -e2 - psi3], axis=1)

    sn1, cs1 = np.sin(th1), np.cos(th1)
    s23, c23 = np.sin(th2 + th3), np.cos(th2 + th3)
    r11, r12, r13 = (R[:, 0, j, None] for j in range(3))
    r21, r22, r23 = (R[:, 1, j, None] for j in range(3))
    r31, r32, r33 = (R[:, 2, j, None] for j in range(3))
    # R_0c^T R = Rz(t4) Ry(t5) Rz(t6)
    m = r13 * s23 * cs1 + r23 * s23 * sn1 + r33 * c23
    th4 = np.arctan2(r23 * cs1 - r13 * sn1, r13 * c23 * cs1 + r23 * c23 * sn1 - r33 * s23)
    th5 = np.arctan2(np.sqrt(np.maximum(1.0 - m * m, 0.0)), m)
    th6 = np.arctan2(r12 * s23 * cs1 + r22 * s23 * sn1 + r32 * c23,
                     -r11 * s23 * cs1 - r21 * s23 * sn1 - r31 * c23)
    # a branch without an arm solution is NaN in all six joints (th4..th6 already are)
    th1[np.isnan(th2) | np.isnan(th3)] = np.nan
    # fill (N, 4 arm solutions, 2 wrists, 6) column by column: no full-size temporaries
    q = out.reshape(n, 4, 2, 6)
    for j, th in enumerate((th1, th2, th3)):
        q[:, :, :, j] = _to_q(robot, j, th)[:, :, None]
    for j, (th, flip) in enumerate(((th4, math.pi), (th5, None), (th6, -math.pi)), start=3):
        q[:, :, 0, j] = _to_q(robot, j, th)
        q[:, :, 1, j] = _to_q(robot, j, -th if flip is None else th + flip)


def nearest_in_limits(robot: Robot, q, q_ref=None, margin_rad: float = 0.0) -> np.ndarray:
    """For every joint, the 2*pi*k equivalent of q inside [lower + margin, upper - margin] that
    is nearest to q_ref (default 0, i.e. the principal value); a solution with any joint that has
    no such equivalent becomes NaN. q: (..., 6); q_ref broadcasts against q (e.g. (N, 1, 6) for
    (N, 8, 6) solutions, or (6,))."""
    q = np.asarray(q, dtype=float)
    return _nearest_in_limits(robot, wrap_angle(q), q_ref, margin_rad)


def _nearest_in_limits(robot: Robot, base: np.ndarray, q_ref, margin_rad: float) -> np.ndarray:
    # base: angles already wrapped to [-pi, pi)
    ref = None if q_ref is None else np.asarray(q_ref, dtype=float)
    shape = base.shape if ref is None else np.broadcast_shapes(base.shape, ref.shape)
    out = np.empty(shape)
    lo = robot.lower_rad + margin_rad
    hi = robot.upper_rad - margin_rad
    bad = np.zeros(shape[:-1], dtype=bool)
    for j in range(6):
        b = base[..., j]
        # the shifts 2*pi*k that can land inside [lo, hi] at all
        ks = range(int(math.ceil((lo[j] - math.pi) / _TWO_PI)),
                   int(math.floor((hi[j] + math.pi) / _TWO_PI)) + 1)
        if list(ks) == [0] and ref is None:
            out[..., j] = b
            bad |= (b < lo[j]) | (b > hi[j])
            continue
        best = np.full(shape[:-1], np.nan)
        cost = np.full(shape[:-1], np.inf)
        r = 0.0 if ref is None else ref[..., j]
        for k in ks:
            c = b + _TWO_PI * k
            d = np.abs(c - r)
            take = (c >= lo[j]) & (c <= hi[j]) & (d < cost)
            np.copyto(best, c, where=take)
            np.copyto(cost, d, where=take)
        out[..., j] = best
        bad |= np.isnan(best)
    out[bad] = np.nan
    return out


def ik_in_limits(robot: Robot, T, margin_rad: float = 0.0, q_prev=None) -> np.ndarray:
    """ik() filtered by the joint limits (shrunk by margin_rad): (N, 4, 4) -> (N, 8, 6), each
    joint moved to the +-360 deg equivalent within limits nearest to q_prev ((N, 6) or (6,);
    default: nearest to zero). NaN where a branch has no solution within the limits."""
    Tb, single = _batch_T(T)
    n = Tb.shape[0]
    ref = None
    if q_prev is not None:
        ref = np.asarray(q_prev, dtype=float)
        ref = np.broadcast_to(ref.reshape(-1, 1, 6) if ref.ndim == 2 else ref.reshape(1, 1, 6),
                              (n, 1, 6))
    out = np.empty((n, 8, 6))
    sol = np.empty((min(n, _BLOCK), 8, 6))
    for s in range(0, n, _BLOCK):
        e = min(s + _BLOCK, n)
        _ik_block(robot, Tb[s:e], sol[:e - s])
        out[s:e] = _nearest_in_limits(robot, sol[:e - s], None if ref is None else ref[s:e],
                                      margin_rad)
    return out[0] if single else out


def unwrap_path(robot: Robot, q, q_start=None, margin_rad: float = 0.0
                ) -> tuple[np.ndarray, np.ndarray]:
    """Make a joint path (M, 6) of one branch continuous: unwrap each joint along the path, then
    shift it by the 2*pi*k that leaves the fewest points outside the limits (ties: start nearest
    q_start, default the shift nearest zero). Returns (q (M, 6), within_limits (M,) bool)."""
    q = np.asarray(q, dtype=float).reshape(-1, 6)
    out = np.unwrap(q, axis=0)
    lo = robot.lower_rad + margin_rad
    hi = robot.upper_rad - margin_rad
    for j in range(6):
        kmax = int(math.ceil((max(abs(lo[j]), abs(hi[j])) + 2 * math.pi) / _TWO_PI)) + 1
        ks = np.arange(-kmax, kmax + 1)
        shifted = out[:, j, None] + _TWO_PI * ks
        bad = ((shifted < lo[j]) | (shifted > hi[j])).sum(axis=0)
        ref = 0.0 if q_start is None else float(np.asarray(q_start)[j])
        start = np.abs(shifted[0] - ref) if len(out) else np.zeros(len(ks))
        best = np.lexsort((start, bad))[0]
        out[:, j] = shifted[:, best]
    ok = np.all((out >= lo) & (out <= hi), axis=1)
    return out, ok


# ---- configuration and margins -----------------------------------------------------------------

def _arm_geometry(robot: Robot, q: np.ndarray):
    th = _theta(robot, q)
    psi3 = math.atan2(robot.a2, robot.c3)
    k = math.hypot(robot.a2, robot.c3)
    elbow = wrap_angle(th[:, 2] + psi3)
    # wrist centre along the arm's own forward direction (axis-1 frame x)
    reach = robot.c2 * np.sin(th[:, 1]) + k * np.sin(th[:, 1] + th[:, 2] + psi3) + robot.a1
    return th, elbow, reach


def branch_of(robot: Robot, q) -> np.ndarray:
    """IK branch index (0..7) of joint vectors, consistent with ik(): (N, 6) -> (N,) int."""
    qb, single = _batch_q(q)
    th, elbow, reach = _arm_geometry(robot, qb)
    wrist = wrap_angle(th[:, 4]) < 0
    br = 4 * (reach < 0) + 2 * (elbow < 0) + wrist
    br = br.astype(np.int64)
    return br[0] if single else br


def confdata(robot: Robot, q) -> np.ndarray:
    """ABB confdata [cf1, cf4, cf6, cfx] of joint vectors: (N, 6) rad -> (N, 4) int.
    cf1/cf4/cf6 = floor(angle_deg / 90); cfx = 4*(wrist centre behind axis 1) + 2*(wrist centre
    behind the lower arm, i.e. q3 beyond -90 deg - atan2(a2, c3)) + (q5 < 0)."""
    qb, single = _batch_q(q)
    _, elbow, reach = _arm_geometry(robot, qb)
    quad = np.floor(np.degrees(qb[:, [0, 3, 5]]) / 90.0 + 1e-9).astype(np.int64)
    cfx = 4 * (reach < 0) + 2 * (elbow < 0) + (qb[:, 4] < 0)
    out = np.column_stack([quad, cfx.astype(np.int64)])
    return out[0] if single else out


@dataclass(frozen=True)
class Margins:
    """Distances of joint vectors from the limits and the singularities (all (N, ...))."""
    lower_rad: np.ndarray       # (N, 6) q - lower limit
    upper_rad: np.ndarray       # (N, 6) upper limit - q
    wrist_rad: np.ndarray       # (N,) |theta5| (|q5| on ABB): 0 = wrist singularity
    elbow_rad: np.ndarray       # (N,) angle from the stretched / folded arm (elbow singularity)
    shoulder_m: np.ndarray      # (N,) distance of the wrist centre from the axis-1 line
    manipulability: np.ndarray  # (N,) |det J| (Yoshikawa's measure for a square Jacobian)

    @property
    def limit_rad(self) -> np.ndarray:
        """(N, 6) distance to the nearer limit of each joint (negative outside)."""
        return np.minimum(self.lower_rad, self.upper_rad)

    @property
    def min_limit_rad(self) -> np.ndarray:
        """(N,) smallest joint-limit distance over the six joints."""
        return self.limit_rad.min(axis=1)


def margins(robot: Robot, q) -> Margins:
    """Joint-limit and singularity margins of joint vectors (N, 6), vectorised."""
    qb, _ = _batch_q(q)
    th, elbow, _ = _arm_geometry(robot, qb)
    wc = fk(robot, qb)
    wc = wc[:, :3, 3] - robot.c4 * wc[:, :3, 2]
    shoulder = np.hypot(wc[:, 0], wc[:, 1])
    return Margins(
        lower_rad=qb - robot.lower_rad,
        upper_rad=robot.upper_rad - qb,
        wrist_rad=np.abs(wrap_angle(th[:, 4])),
        elbow_rad=np.minimum(np.abs(elbow), math.pi - np.abs(elbow)),
        shoulder_m=shoulder,
        manipulability=_manipulability(robot, qb),
    )


def _manipulability(robot: Robot, q: np.ndarray) -> np.ndarray:
    # |det J| does not depend on the reference point, so take the wrist centre: the Jacobian is
    # block triangular there and |det J| = |reach| * c2 * k * |sin(elbow)| * |sin(theta5)|
    # (axis 1 lever, the lower arm / forearm parallelogram, the wrist axes' spread).
    # tests check this against pinocchio's Jacobian.
    th, elbow, reach = _arm_geometry(robot, q)
    k = math.hypot(robot.a2, robot.c3)
    return np.abs(reach * robot.c2 * k * np.sin(elbow) * np.sin(th[:, 4]))
