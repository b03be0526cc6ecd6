"""Rotation maps with NaN-safe values and gradients.

Quaternions are stored scalar-first, `(w, x, y, z)`. Every map here has a Taylor branch at the
singular point (zero angle for `exp`/`log`, angle π for `log`) selected with `jnp.where` on a
*safe* argument, so that neither the value nor the gradient of the branch not taken can be NaN.
"""

from __future__ import annotations

import jax.numpy as jnp

_SMALL = 1e-10  # squared angle below which the Taylor branch is used (float64 and float32 safe)


# --- component ("entries") forms -----------------------------------------------------------
# The same maps on quaternions and vectors given as tuples of arrays of any (equal) shape, and
# rotation matrices as nested lists. The solvers' and the posterior's hot loops use these
# directly: XLA's CPU backend runs stacking, reductions and products over tiny axes far slower
# than the same arithmetic on whole component arrays (see `estimate/_camera.py`). The array
# forms below are these, stacked.

def quat_from_rotvec_entries(v0, v1, v2):
    """`(w, x, y, z)` of the rotation vector with components `(v0, v1, v2)`."""
    theta_sq = v0 * v0 + v1 * v1 + v2 * v2
    small = theta_sq < _SMALL
    theta_safe = jnp.sqrt(jnp.where(small, 1.0, theta_sq))
    # sin(θ/2)/θ and cos(θ/2), with their Taylor series at θ = 0.
    sinc_half = jnp.where(small, 0.5 - theta_sq / 48.0, jnp.sin(0.5 * theta_safe) / theta_safe)
    w = jnp.where(small, 1.0 - theta_sq / 8.0, jnp.cos(0.5 * theta_safe))
    return w, sinc_half * v0, sinc_half * v1, sinc_half * v2


def rotvec_from_quat_entries(q):
    """Rotation-vector components of the unit quaternion `q = (w, x, y, z)`, angle in [0, π]
    (the sign of `q` chosen with w ≥ 0)."""
    sign = jnp.where(q[0] < 0, -1.0, 1.0)
    w, x, y, z = (sign * c for c in q)
    n_sq = x * x + y * y + z * z
    small = n_sq < _SMALL
    n_safe = jnp.sqrt(jnp.where(small, 1.0, n_sq))
    w_safe = jnp.where(small, w, 1.0)
    # angle = 2 atan2(|v|, w); factor = angle / |v|, Taylor at |v| → 0: 2/w (1 - |v|²/(3w²)).
    factor = jnp.where(small, 2.0 / w_safe - (2.0 / 3.0) * n_sq / w_safe**3,
                       2.0 * jnp.arctan2(n_safe, w) / n_safe)
    return factor * x, factor * y, factor * z


def quat_multiply_entries(a, b):
    """Hamilton product `a ⊗ b` of quaternions given as `(w, x, y, z)` tuples."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def rotation_entries(q):
    """The rotation matrix of a unit quaternion `q` (an array `(4,)` or a `(w, x, y, z)` tuple)
    as nested lists of its nine entries."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]


def left_jacobian_apply(phi, v):
    """`J_l(φ) v` for the left Jacobian of SO(3), `exp(φ + ε) = exp(J_l(φ) ε) exp(φ)`, with
    `φ, v (3,)`."""
    th2 = phi[0] ** 2 + phi[1] ** 2 + phi[2] ** 2
    small = th2 < 1e-8
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    a = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    b = jnp.where(small, 1.0 / 6.0 - th2 / 120.0, (th - jnp.sin(th)) / (th2s * th))
    pv = jnp.cross(phi, v)
    return v + a * pv + b * jnp.cross(phi, pv)


# --- array forms ------------------------------------------------------------------------------

def _stack(entries):
    return jnp.stack(entries, axis=-1)


def quat_from_rotvec(rotvec: jnp.ndarray) -> jnp.ndarray:
    """Unit quaternion `(…,4)` of the rotation vector `rotvec (…,3)` (axis × angle, radians)."""
    rotvec = jnp.asarray(rotvec)
    return _stack(quat_from_rotvec_entries(rotvec[..., 0], rotvec[..., 1], rotvec[..., 2]))


def rotvec_from_quat(quat: jnp.ndarray) -> jnp.ndarray:
    """Rotation vector `(…,3)` of a unit quaternion `(…,4)`, angle in [0, π].

    The quaternion's sign is chosen with w ≥ 0, so q and -q give the same vector; at angle π
    the axis direction follows the sign of the stored vector part.
    """
    quat = jnp.asarray(quat)
    return _stack(rotvec_from_quat_entries(tuple(quat[..., k] for k in range(4))))


def quat_multiply(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Hamilton product a ⊗ b, so that R(a ⊗ b) = R(a) R(b)."""
    return _stack(quat_multiply_entries(tuple(a[..., k] for k in range(4)),
                                        tuple(b[..., k] for k in range(4))))


def quat_conjugate(q: jnp.ndarray) -> jnp.ndarray:
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def matrix_from_quat(q: jnp.ndarray) -> jnp.ndarray:
    """Rotation matrix `(…,3,3)` of a unit quaternion `(…,4)` (polynomial, smooth everywhere)."""
    rows = rotation_entries(tuple(q[..., k] for k in range(4)))
    return jnp.stack([jnp.stack(row, -1) for row in rows], axis=-2)


def quat_from_matrix(m: jnp.ndarray) -> jnp.ndarray:
    """Unit quaternion of a rotation matrix `(…,3,3)` (Shepperd's method, branch-safe).

    All four candidate formulas are evaluated with clamped square roots and the one with the
    largest pivot is kept, so no branch produces NaN values or gradients.
    """
    m = jnp.asarray(m)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    pivots = jnp.stack([tr, m00, m11, m22], axis=-1)
    k = jnp.argmax(pivots, axis=-1)

    def _root(x):
        return jnp.sqrt(jnp.maximum(x, 1e-12))

    s0 = 2 * _root(1 + tr)
    q0 = jnp.stack(
        [0.25 * s0, (m[..., 2, 1] - m[..., 1, 2]) / s0, (m[..., 0, 2] - m[..., 2, 0]) / s0,
         (m[..., 1, 0] - m[..., 0, 1]) / s0], -1)
    s1 = 2 * _root(1 + m00 - m11 - m22)
    q1 = jnp.stack(
        [(m[..., 2, 1] - m[..., 1, 2]) / s1, 0.25 * s1, (m[..., 0, 1] + m[..., 1, 0]) / s1,
         (m[..., 0, 2] + m[..., 2, 0]) / s1], -1)
    s2 = 2 * _root(1 + m11 - m00 - m22)
    q2 = jnp.stack(
        [(m[..., 0, 2] - m[..., 2, 0]) / s2, (m[..., 0, 1] + m[..., 1, 0]) / s2, 0.25 * s2,
         (m[..., 1, 2] + m[..., 2, 1]) / s2], -1)
    s3 = 2 * _root(1 + m22 - m00 - m11)
    q3 = jnp.stack(
        [(m[..., 1, 0] - m[..., 0, 1]) / s3, (m[..., 0, 2] + m[..., 2, 0]) / s3,
         (m[..., 1, 2] + m[..., 2, 1]) / s3, 0.25 * s3], -1)
    q = jnp.select(
        [k[..., None] == 0, k[..., None] == 1, k[..., None] == 2], [q0, q1, q2], q3
    )
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return jnp.where(q[..., :1] < 0, -q, q)


def matrix_from_rotvec(rotvec: jnp.ndarray) -> jnp.ndarray:
    return matrix_from_quat(quat_from_rotvec(rotvec))


def rotvec_from_matrix(m: jnp.ndarray) -> jnp.ndarray:
    return rotvec_from_quat(quat_from_matrix(m))


def skew(v: jnp.ndarray) -> jnp.ndarray:
    """Cross-product matrix `[v]×` with `[v]× w = v × w`."""
    x, y, z = jnp.moveaxis(v, -1, 0)
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([zero, -z, y], -1), jnp.stack([z, zero, -x], -1), jnp.stack([-y, x, zero], -1)],
        axis=-2,
    )
