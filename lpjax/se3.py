"""SE(3) poses with unit quaternions (w, x, y, z), scalar first.

A :class:`Pose` maps body-frame points to the world: g(v) = R(q) v + t. Poses are
pytrees with leading batch dimensions: ``position`` (..., 3), ``quaternion``
(..., 4).

Kinematics (paper eqns kinematicsSE3, kinematicsSE32) with the rotation written
as a unit quaternion:

    p_dot = R(q) e0 u,          q_dot = 0.5 q (x) (0, omega)

with the body-frame angular velocity omega and the body-frame velocity direction
e0 (the paper's experiments use e0 = (1, 0, 0)).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import _config  # noqa: F401  (x64)
from . import _validate as V
from ._batch import broadcast_batch, vectorize
from ._pytree import build, is_concrete, pytree_dataclass

Array = jax.Array

#: Quaternions whose norm differs from 1 by at most this are normalised silently;
#: beyond it the constructor raises ``ValueError`` (a likely bug upstream).
QUAT_NORM_TOL = 1e-6


def quat_multiply(a: Array, b: Array) -> Array:
    """Hamilton product a (x) b of quaternions (..., 4), wxyz."""
    a, b = broadcast_batch([a, b], [1, 1])
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conjugate(q: Array) -> Array:
    """Conjugate (w, -x, -y, -z); the inverse of a unit quaternion."""
    q = jnp.asarray(q)
    return q * jnp.broadcast_to(jnp.array([1.0, -1.0, -1.0, -1.0]), q.shape)


def quat_normalize(q: Array) -> Array:
    """q / |q|, with the identity returned for q = 0 (guarded, finite gradient)."""
    q = jnp.asarray(q, jnp.float64)
    n2 = jnp.sum(q * q, axis=-1, keepdims=True)
    safe = n2 > jnp.finfo(q.dtype).tiny
    n = jnp.sqrt(jnp.where(safe, n2, 1.0))
    ident = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0]), q.shape)
    return jnp.where(safe, q / n, ident)


def _quat_to_matrix1(q: Array) -> Array:
    # Homogeneous form: exact rotation for unit q, and R(q) = R(q/|q|) |q|^2 otherwise;
    # callers that want a rotation for non-unit q normalise first.
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


_quat_to_matrix = vectorize(_quat_to_matrix1, "(n)->(m,m)")


# Traced once per argument signature (jax.jit; see lpjax/collision/_kernels.py).
@jax.jit
def quat_to_matrix(q: Array) -> Array:
    """Rotation matrix (..., 3, 3) of unit quaternions (..., 4)."""
    return _quat_to_matrix(jnp.asarray(q, jnp.float64))


def _matrix_to_quat1(r: Array) -> Array:
    # Shepperd's method: pick the largest of the four candidate denominators.
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    cands = jnp.array([tr, r[0, 0], r[1, 1], r[2, 2]])
    k = jnp.argmax(cands)

    def from_w():
        s = jnp.sqrt(jnp.maximum(1.0 + tr, 1e-300)) * 2
        return jnp.array(
            [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
        )

    def from_x():
        s = jnp.sqrt(jnp.maximum(1.0 + r[0, 0] - r[1, 1] - r[2, 2], 1e-300)) * 2
        return jnp.array(
            [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
        )

    def from_y():
        s = jnp.sqrt(jnp.maximum(1.0 + r[1, 1] - r[0, 0] - r[2, 2], 1e-300)) * 2
        return jnp.array(
            [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
        )

    def from_z():
        s = jnp.sqrt(jnp.maximum(1.0 + r[2, 2] - r[0, 0] - r[1, 1], 1e-300)) * 2
        return jnp.array(
            [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
        )

    q = jax.lax.switch(k, [from_w, from_x, from_y, from_z])
    q = q * jnp.where(q[0] < 0, -1.0, 1.0)  # canonical hemisphere w >= 0
    return q / jnp.linalg.norm(q)


_matrix_to_quat = vectorize(_matrix_to_quat1, "(m,m)->(n)")


def matrix_to_quat(r: Array) -> Array:
    """Unit quaternion (..., 4), w >= 0, of rotation matrices (..., 3, 3)."""
    return _matrix_to_quat(jnp.asarray(r, jnp.float64))


def axis_angle_to_quat(axis: Array, angle: Array) -> Array:
    """Quaternion of a rotation by ``angle`` (rad) about ``axis`` (normalised here)."""
    axis = jnp.asarray(axis, jnp.float64)
    angle = jnp.asarray(angle, jnp.float64)
    axis, angle = broadcast_batch([axis, angle], [1, 0])
    n = jnp.linalg.norm(axis, axis=-1, keepdims=True)
    unit = axis / jnp.where(n > 0, n, 1.0)
    half = 0.5 * angle[..., None]
    return jnp.concatenate([jnp.cos(half), jnp.sin(half) * unit], axis=-1)


@jax.jit
def quat_rotate(q: Array, v: Array) -> Array:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    q, v = broadcast_batch([jnp.asarray(q, jnp.float64), jnp.asarray(v, jnp.float64)], [1, 1])
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def quat_derivative(q: Array, omega: Array) -> Array:
    """q_dot = 0.5 q (x) (0, omega), omega in the body frame (eqn kinematicsSE32)."""
    omega = jnp.asarray(omega, jnp.float64)
    pure = jnp.concatenate([jnp.zeros(omega.shape[:-1] + (1,)), omega], axis=-1)
    return 0.5 * quat_multiply(q, pure)


def position_derivative(q: Array, u: Array, e0: Any = (1.0, 0.0, 0.0)) -> Array:
    """p_dot = R(q) e0 u (eqn kinematicsSE3), u the scalar speed."""
    q = jnp.asarray(q, jnp.float64)
    u = jnp.asarray(u, jnp.float64)
    e = jnp.broadcast_to(jnp.asarray(e0, jnp.float64), q.shape[:-1] + (3,))
    return quat_rotate(q, e) * u[..., None]


def body_angular_velocity(q: Array, q_dot: Array) -> Array:
    """omega = 2 Im(q* (x) q_dot) for unit q: inverse of :func:`quat_derivative`."""
    return 2.0 * quat_multiply(quat_conjugate(q), q_dot)[..., 1:]


def _check_quaternion(name: str, q: Any) -> np.ndarray:
    V.check_last_dim(name, q, 4)
    V.check_finite(name, q)
    arr = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(arr, axis=-1)
    bad = np.abs(n - 1.0) > QUAT_NORM_TOL
    if np.any(bad):
        worst = float(n.reshape(-1)[np.argmax(np.abs(n - 1.0).reshape(-1))])
        raise ValueError(
            f"{name}: quaternions (w, x, y, z) must have unit norm within {QUAT_NORM_TOL:g} "
            f"(they are then normalised); found norm {worst!r}"
        )
    return arr / n[..., None]


@pytree_dataclass
class Pose:
    """A rigid transform g(v) = R(q) v + t, batched.

    Attributes:
        position: t, (..., 3).
        quaternion: q, (..., 4), unit, (w, x, y, z).
    """

    position: Array  # (..., 3)
    quaternion: Array  # (..., 4)

    def __init__(self, position: Any, quaternion: Any = (1.0, 0.0, 0.0, 0.0)):
        if is_concrete(position, quaternion):
            V.check_last_dim("position", position, 3)
            V.check_finite("position", position)
            quaternion = _check_quaternion("quaternion", quaternion)
            position, quaternion = broadcast_batch(
                [jnp.asarray(position, jnp.float64), jnp.asarray(quaternion, jnp.float64)], [1, 1]
            )
        else:
            position = jnp.asarray(position, jnp.float64)
            quaternion = quat_normalize(quaternion)
        object.__setattr__(self, "position", jnp.asarray(position, jnp.float64))
        object.__setattr__(self, "quaternion", jnp.asarray(quaternion, jnp.float64))

    # ----- constructors -------------------------------------------------------
    @classmethod
    def identity(cls, batch_shape: tuple[int, ...] = ()) -> Pose:
        return build(
            cls,
            position=jnp.zeros(batch_shape + (3,)),
            quaternion=jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0]), batch_shape + (4,)),
        )

    @classmethod
    def from_axis_angle(cls, axis: Any, angle: Any, position: Any = (0.0, 0.0, 0.0)) -> Pose:
        """Rotation by ``angle`` (rad) about ``axis`` (any non-zero length), then translation."""
        V.check_last_dim("axis", axis, 3)
        V.check_finite("axis", axis)
        V.check_finite("angle", angle)
        if is_concrete(axis) and np.any(np.linalg.norm(np.asarray(axis, float), axis=-1) == 0):
            raise ValueError("axis: the rotation axis must be non-zero")
        return cls(position, axis_angle_to_quat(axis, angle))

    @classmethod
    def from_matrix(cls, matrix: Any) -> Pose:
        """From a homogeneous transform (..., 4, 4) or a rotation matrix (..., 3, 3)."""
        m = jnp.asarray(matrix, jnp.float64)
        if m.shape[-2:] == (4, 4):
            rot, pos = m[..., :3, :3], m[..., :3, 3]
        elif m.shape[-2:] == (3, 3):
            rot, pos = m, jnp.zeros(m.shape[:-2] + (3,))
        else:
            raise ValueError(f"matrix: expected shape (..., 4, 4) or (..., 3, 3), got {m.shape}")
        if is_concrete(m):
            V.check_finite("matrix", m)
            r = np.asarray(rot)
            err = np.abs(np.swapaxes(r, -1, -2) @ r - np.eye(3)).max() if r.size else 0.0
            if err > 1e-6 or np.any(np.linalg.det(r) <= 0):
                raise ValueError(
                    "matrix: the rotation block must be orthonormal with det +1 "
                    f"(max |R^T R - I| = {err:.3g})"
                )
        return cls(pos, matrix_to_quat(rot))

    @classmethod
    def from_scipy(cls, quat_xyzw: Any, position: Any = (0.0, 0.0, 0.0)) -> Pose:
        """From scipy's scalar-last (x, y, z, w) quaternion order."""
        q = jnp.asarray(quat_xyzw, jnp.float64)
        V.check_last_dim("quat_xyzw", q, 4)
        return cls(position, jnp.concatenate([q[..., 3:], q[..., :3]], axis=-1))

    # ----- conversions --------------------------------------------------------
    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.position.shape[:-1])

    def rotation_matrix(self) -> Array:
        return quat_to_matrix(self.quaternion)

    def to_matrix(self) -> Array:
        """Homogeneous transform (..., 4, 4)."""
        r = self.rotation_matrix()
        top = jnp.concatenate([r, self.position[..., :, None]], axis=-1)
        bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0]), r.shape[:-2] + (1, 4))
        return jnp.concatenate([top, bottom], axis=-2)

    def to_scipy(self) -> Array:
        """Quaternion in scipy's (x, y, z, w) order."""
        q = self.quaternion
        return jnp.concatenate([q[..., 1:], q[..., :1]], axis=-1)

    # ----- group operations ---------------------------------------------------
    def apply(self, points: Array) -> Array:
        """g(v) = R v + t for body-frame points (..., 3) -> world frame."""
        V.check_last_dim("points", points, 3)
        rotated = quat_rotate(self.quaternion, points)
        pos = jnp.broadcast_to(self.position, rotated.shape)
        return rotated + pos

    def apply_inverse(self, points: Array) -> Array:
        """g^{-1}(w) = R^T (w - t) for world points (..., 3) -> body frame."""
        V.check_last_dim("points", points, 3)
        points, pos = broadcast_batch([jnp.asarray(points, jnp.float64), self.position], [1, 1])
        return quat_rotate(quat_conjugate(self.quaternion), points - pos)

    def rotate(self, directions: Array) -> Array:
        """R d: rotate directions (gradients, normals); translations do not apply."""
        V.check_last_dim("directions", directions, 3)
        return quat_rotate(self.quaternion, directions)

    def rotate_inverse(self, directions: Array) -> Array:
        """R^T d."""
        V.check_last_dim("directions", directions, 3)
        return quat_rotate(quat_conjugate(self.quaternion), directions)

    def inverse(self) -> Pose:
        qc = quat_conjugate(self.quaternion)
        return build(Pose, position=-quat_rotate(qc, self.position), quaternion=qc)

    def compose(self, other: Pose) -> Pose:
        """self o other: first ``other``, then ``self`` (points: self(other(v)))."""
        q = quat_multiply(self.quaternion, other.quaternion)
        return build(Pose, position=self.apply(other.position), quaternion=q)

    def __matmul__(self, other: Pose) -> Pose:
        return self.compose(other)

    def relative_to(self, other: Pose) -> Pose:
        """other^{-1} o self: this pose expressed in ``other``'s frame."""
        return other.inverse().compose(self)
