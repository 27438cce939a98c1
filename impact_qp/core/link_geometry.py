# SPDX-License-Identifier: BSD-3-Clause
"""Collision geometry of the arm's links, as the controller's model knows it (no ROS, no I/O
beyond reading the URDF's meshes).

The paper's impact model has one contact point. An arm that keeps moving after an impact can
strike the wall with other links too (the wrist, say), and nothing in (16)-(22) bounds those
impacts. The controller therefore carries the URDF's collision geometry, reduced to what the
distance to a plane needs: the convex hull's vertices of every collision shape (pybullet
collides a moving link's mesh as its convex hull, so this is the simulator's shape too), grouped
by the joint that moves them. For a plane of unit normal n, a convex set's support point along
−n is its closest point to the plane, so :meth:`LinkGeometry.support` is exact for boxes and
meshes and for spheres and cylinders up to the sampling stated there.
"""

from __future__ import annotations

import dataclasses
import math
from typing import List, Optional, Tuple

import numpy as np
import pinocchio as pin

from impact_qp.core.errors import ConfigurationError
from impact_qp.core.jit import kernel

_CYLINDER_SAMPLES = 24     # points on each rim of a cylinder


@dataclasses.dataclass
class Body:
    """The collision shapes moved by one joint.

    Attributes:
        joint: Pinocchio joint index.
        name: the URDF links of the shapes, joined with '+'.
        points: vertices in the joint frame (k×3) [m].
        radius: sphere-swept radius added to every point (spheres, capsules) [m].

    """

    joint: int
    name: str
    points: np.ndarray
    radius: np.ndarray


@dataclasses.dataclass
class Support:
    """Support point of each body along −n at one configuration (world frame).

    Attributes:
        names: body names.
        advance: s = −nᵀp + radius of the support point, the body's furthest reach towards a
            wall of outward normal n [m].
        rows: −nᵀ J_p (bodies × n): ṡ = rows q̇ [m/rad].
        drift: −nᵀ (J̇_p q̇), the classical acceleration of the point along −n at q̈ = 0 [m/s²].

    """

    names: List[str]
    advance: np.ndarray
    rows: np.ndarray
    drift: np.ndarray

    def copy(self) -> 'Support':
        """A copy whose arrays do not change with the next :meth:`LinkGeometry.support`."""
        return Support(list(self.names), self.advance.copy(), self.rows.copy(),
                       self.drift.copy())


def _shape_points(geometry) -> Tuple[np.ndarray, float]:
    """Vertices (k×3, shape frame) and swept radius of one coal shape."""
    kind = type(geometry).__name__
    if hasattr(geometry, 'vertices'):
        verts = np.array(geometry.vertices(), dtype=float)
        if verts.shape[0] > 4:
            from scipy.spatial import ConvexHull
            try:
                verts = verts[ConvexHull(verts).vertices]
            except Exception:           # degenerate (flat) meshes keep every vertex
                pass
        return verts, 0.0
    if kind == 'Box':
        h = np.asarray(geometry.halfSide, dtype=float)
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        return signs * h, 0.0
    if kind == 'Sphere':
        return np.zeros((1, 3)), float(geometry.radius)
    if kind == 'Capsule':
        h = float(geometry.halfLength)
        return np.array([[0.0, 0.0, -h], [0.0, 0.0, h]]), float(geometry.radius)
    if kind == 'Cylinder':
        h, r = float(geometry.halfLength), float(geometry.radius)
        a = 2.0 * np.pi * np.arange(_CYLINDER_SAMPLES) / _CYLINDER_SAMPLES
        # Rim points on a circle of radius r / cos(π/N) circumscribe the true cylinder.
        rr = r / np.cos(np.pi / _CYLINDER_SAMPLES)
        rim = np.stack([rr * np.cos(a), rr * np.sin(a), np.zeros_like(a)], axis=1)
        return np.concatenate([rim + [0, 0, -h], rim + [0, 0, h]]), 0.0
    raise ConfigurationError(f'collision shape {kind} is not supported by the clearance model')


def collision_points(model: pin.Model, urdf_text: str) -> List[Tuple[int, str, np.ndarray,
                                                                     np.ndarray]]:
    """Every collision shape of a moving link as (joint, link, points, radius): the points
    (k×3, in the frame of the Pinocchio joint that moves the link) and the swept radius of
    each, as :class:`LinkGeometry` reads them (shapes fixed to the world are left out)."""
    try:
        geom = pin.buildGeomFromUrdfString(model, urdf_text, pin.GeometryType.COLLISION)
    except (RuntimeError, ValueError) as exc:
        raise ConfigurationError(f'cannot load the collision geometry: {exc}') from exc
    out = []
    for obj in geom.geometryObjects:
        if obj.parentJoint == 0:
            continue
        pts, radius = _shape_points(obj.geometry)
        scale = (np.asarray(obj.meshScale, dtype=float) if hasattr(obj.geometry, 'vertices')
                 else 1.0)
        pts = (obj.placement.rotation @ (pts * scale).T).T + obj.placement.translation
        out.append((int(obj.parentJoint), model.frames[obj.parentFrame].name, pts,
                    np.full(len(pts), radius)))
    return out


class LinkGeometry:
    """Collision points of every moving link, from the URDF the model was built from."""

    def __init__(self, model: pin.Model, urdf_text: str, exclude_joint: Optional[int] = None,
                 exclude_ahead_of: Optional[Tuple[pin.SE3, float]] = None,
                 tool_axis: Tuple[float, float, float] = (0.0, 0.0, 1.0)) -> None:
        """Build from the URDF's collision shapes.

        ``exclude_ahead_of`` = (placement of the contact frame in joint ``exclude_joint``,
        depth): points of that joint's shapes less than ``depth`` behind the contact point
        along ``tool_axis`` (in the contact frame, the direction the tool faces) belong to the
        tool that carries the contact point and are left out (they lead by design).
        """
        axis = np.asarray(tool_axis, dtype=float)
        axis = axis / np.linalg.norm(axis)
        try:
            geom = pin.buildGeomFromUrdfString(model, urdf_text, pin.GeometryType.COLLISION)
        except (RuntimeError, ValueError) as exc:
            raise ConfigurationError(f'cannot load the collision geometry: {exc}') from exc
        by_joint = {}
        for obj in geom.geometryObjects:
            if obj.parentJoint == 0:
                continue                  # fixed to the world: no control can move it
            pts, radius = _shape_points(obj.geometry)
            has_mesh = hasattr(obj.geometry, 'vertices')
            scale = np.asarray(obj.meshScale, dtype=float) if has_mesh else 1.0
            pts = (obj.placement.rotation @ (pts * scale).T).T + obj.placement.translation
            link = model.frames[obj.parentFrame].name
            entry = by_joint.setdefault(obj.parentJoint, ([], [], []))
            keep = np.ones(len(pts), dtype=bool)
            if exclude_ahead_of is not None and obj.parentJoint == exclude_joint:
                placement, depth = exclude_ahead_of
                local = (placement.rotation.T @ (pts - placement.translation).T).T
                keep = local @ axis + radius < -depth
            if keep.any():
                entry[0].append(pts[keep])
                entry[1].append(np.full(int(keep.sum()), radius))
                if link not in entry[2]:
                    entry[2].append(link)
        # A joint whose every point was left out (all of it ahead of the contact point: the
        # tool) has no body.
        self.bodies: List[Body] = [
            Body(joint=j, name='+'.join(v[2]), points=np.concatenate(v[0]),
                 radius=np.concatenate(v[1])) for j, v in sorted(by_joint.items()) if v[0]]
        self._masks: Optional[np.ndarray] = None    # per body: the joints that move it

    @property
    def names(self) -> List[str]:
        return [b.name for b in self.bodies]

    def _prepare(self, model: pin.Model) -> None:
        """Once: which joints move each body (its Jacobian's columns), the bodies' points
        padded to one (bodies × points × 3) array (a body's first point repeats; a repeat
        never wins the support search over the point it copies), and the outputs."""
        self._joints = [b.joint for b in self.bodies]
        self._masks = np.array([[1.0 if k in set(model.supports[j]) else 0.0
                                 for k in range(1, model.njoints)] for j in self._joints])
        width = max(len(b.points) for b in self.bodies)
        m = len(self.bodies)
        self._points = np.empty((m, width, 3))
        self._radius = np.empty((m, width))
        for i, body in enumerate(self.bodies):
            k = len(body.points)
            self._points[i, :k], self._radius[i, :k] = body.points, body.radius
            self._points[i, k:], self._radius[i, k:] = body.points[0], body.radius[0]
        self._placements = np.empty((m, 4, 4))
        self._d, self._motion = np.empty(3), np.empty(12)
        # The joints' placements from q where every joint is one of _JOINT_KINDS (the arms
        # here), else read from Pinocchio's data one by one.
        kinds = [_JOINT_KINDS.get(model.joints[j].shortname()) for j in range(1, model.njoints)]
        self._kinematics = None
        if None not in kinds:
            self._kinematics = (
                np.array([0] + [model.parents[j] for j in range(1, model.njoints)]),
                np.array([model.jointPlacements[j].homogeneous for j in range(model.njoints)]),
                np.array([-1] + kinds), np.array([0] + [model.joints[j].idx_q
                                                        for j in range(1, model.njoints)]),
                np.empty((model.njoints, 4, 4)), np.array(self._joints))
        self._support = Support(names=self.names, advance=np.empty(m),
                                rows=np.empty((m, model.nv)), drift=np.empty(m))

    def support(self, model: pin.Model, data: pin.Data, n: np.ndarray, q: np.ndarray,
                dq: np.ndarray) -> Support:
        """Support points along −n at (q, q̇), from ``data`` as :meth:`RobotModel.update` (one
        computeAllTerms) left it at (q, q̇): the joint placements, the world-frame joint
        Jacobians ``data.J`` and their time variation ``data.dJ`` (computeAllTerms fills both,
        equal to computeJointJacobiansTimeVariation's to the last bit). The joint placements
        come from q (:func:`joint_placements`) for arms of revolute and prismatic joints along
        their axes, else from ``data``.

        The arrays of the :class:`Support` returned are the same every call, overwritten by
        the next one (copy them to keep them)."""
        if self._masks is None:
            self._prepare(model)
        H = self._placements
        if self._kinematics is not None:
            joint_placements(np.asarray(q, dtype=float), *self._kinematics, H)
        else:
            oMi = data.oMi
            for i, j in enumerate(self._joints):
                H[i] = oMi[j].homogeneous
        d = self._d
        np.negative(n, out=d)
        out = self._support
        support_points(self._points, self._radius, self._masks, H, data.J, data.dJ, d,
                       np.asarray(dq, dtype=float), self._motion, out.advance, out.rows,
                       out.drift)
        return out


# Pinocchio's joint models that joint_placements computes: rotation (0-2) or translation (3-5)
# about/along the joint frame's x, y or z axis.
_JOINT_KINDS = {'JointModelRX': 0, 'JointModelRY': 1, 'JointModelRZ': 2, 'JointModelPX': 3,
                'JointModelPY': 4, 'JointModelPZ': 5}


@kernel
def joint_placements(q, parents, local, kinds, idx_q, world, bodies, out):
    """Forward kinematics: each joint's world placement oMi = oMi[parent] · L · M(q) into
    ``world`` (joints × 4 × 4, the universe first), then those of ``bodies`` into ``out``.
    ``local`` holds the joints' placements L in their parents, ``kinds`` the joint's type
    and axis (see _JOINT_KINDS), ``idx_q`` its coordinate: M(q) turns by q about the axis
    (columns a, b of L mix as c, s) or moves by q along it."""
    world[0, :, :] = 0.0
    for r in range(4):
        world[0, r, r] = 1.0
    for j in range(1, parents.shape[0]):
        kind, value = kinds[j], q[idx_q[j]]
        axis = kind % 3
        a, b = (axis + 1) % 3, (axis + 2) % 3
        c, s = (math.cos(value), math.sin(value)) if kind < 3 else (1.0, 0.0)
        W, L = world[j], local[j]
        for r in range(3):                                        # W = L · M(q)
            W[r, a] = L[r, a] * c + L[r, b] * s
            W[r, b] = L[r, b] * c - L[r, a] * s
            W[r, axis] = L[r, axis]
            W[r, 3] = L[r, 3] + L[r, axis] * value if kind >= 3 else L[r, 3]
        P = world[parents[j]]
        for col in range(4):                                      # W = P · W
            x0, x1, x2 = W[0, col], W[1, col], W[2, col]
            for r in range(3):
                W[r, col] = P[r, 0] * x0 + P[r, 1] * x1 + P[r, 2] * x2 + (
                    P[r, 3] if col == 3 else 0.0)
        W[3, 0], W[3, 1], W[3, 2], W[3, 3] = 0.0, 0.0, 0.0, 1.0
    for i in range(bodies.shape[0]):
        out[i, :, :] = world[bodies[i]]


@kernel
def support_points(points, radius, masks, placements, J, dJ, d, dq, motion, advance, rows,
                   drift):
    """Each body's support point along d = −n, its reach, its rows and its drift, into
    ``advance``, ``rows`` and ``drift`` (one entry or row per body).

    ``points`` (m×w×3) and ``radius`` (m×w) per body in its joint's frame, ``masks`` (m×n) the
    joints that move each body, ``placements`` (m×4×4) the joints' world placements, ``J``
    and ``dJ`` (6×n) the world-frame joint Jacobians and their time variation, ``motion`` a
    workspace of 12 entries. With P the
    support point in the world and (v₀, ω) = J q̇, (a₀, α) = J̇ q̇ over the joints that move
    the body: advance = dᵀP + radius; ṡ = dᵀṗ, ṗ = v₀ + ω × P, so rows = [d; P × d]ᵀ J; and at
    q̈ = 0, s̈ = dᵀp̈ with p̈ = a₀ + α × P + ω × ṗ: drift = [d; P × d]ᵀ (a₀, α) + ṗᵀ (d × ω).
    """
    m, w, n = points.shape[0], points.shape[1], dq.shape[0]
    d0, d1, d2 = d[0], d[1], d[2]
    for i in range(m):
        H = placements[i]
        lx = H[0, 0] * d0 + H[1, 0] * d1 + H[2, 0] * d2       # Rᵀ d, the direction in the
        ly = H[0, 1] * d0 + H[1, 1] * d1 + H[2, 1] * d2       # joint's frame
        lz = H[0, 2] * d0 + H[1, 2] * d1 + H[2, 2] * d2
        best, top = 0, -math.inf
        for k in range(w):
            r = points[i, k, 0] * lx + points[i, k, 1] * ly + points[i, k, 2] * lz + radius[i, k]
            if r > top:
                top, best = r, k
        advance[i] = H[0, 3] * d0 + H[1, 3] * d1 + H[2, 3] * d2 + top
        p0, p1, p2 = points[i, best, 0], points[i, best, 1], points[i, best, 2]
        px = H[0, 0] * p0 + H[0, 1] * p1 + H[0, 2] * p2 + H[0, 3]
        py = H[1, 0] * p0 + H[1, 1] * p1 + H[1, 2] * p2 + H[1, 3]
        pz = H[2, 0] * p0 + H[2, 1] * p1 + H[2, 2] * p2 + H[2, 3]
        line = (d0, d1, d2, py * d2 - pz * d1, pz * d0 - px * d2, px * d1 - py * d0)
        motion[:] = 0.0                  # (v₀, ω, a₀, α) of the body
        for j in range(n):
            s = masks[i, j] * dq[j]
            row = 0.0
            for c in range(6):
                motion[c] += J[c, j] * s
                motion[6 + c] += dJ[c, j] * s
                row += line[c] * J[c, j]
            rows[i, j] = row * masks[i, j]
        wx, wy, wz = motion[3], motion[4], motion[5]
        vx = motion[0] + (wy * pz - wz * py)                  # ṗ = v₀ + ω × P
        vy = motion[1] + (wz * px - wx * pz)
        vz = motion[2] + (wx * py - wy * px)
        acc = 0.0
        for c in range(6):
            acc += line[c] * motion[6 + c]
        drift[i] = acc - (vx * (wy * d2 - wz * d1) + vy * (wz * d0 - wx * d2)
                          + vz * (wx * d1 - wy * d0))
