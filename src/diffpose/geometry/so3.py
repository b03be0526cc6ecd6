"""Rotation maps with NaN-safe values and gradients.

Quaternions are stored scalar-first, `(w, x, y, z)`. Every map here has a Taylor branch at the
singular point (zero angle for `exp`/`log`, angle π for `log`) selected with `jnp.where` on a
*safe* argument, so that neither the value nor the gradient of the branch not taken can be NaN.
"""

from __future__ import annotations

import jax.numpy as jnp

_SMALL = 1e-10  # squared angle below which the Taylor branch is used (float64 and float32 safe)


def quat_from_rotvec(rotvec: jnp.ndarray) -> jnp.ndarray:
    """Unit quaternion `(…,4)` of the rotation vector `rotvec (…,3)` (axis × angle, radians)."""
    rotvec = jnp.asarray(rotvec)
    # explicit sums: XLA's CPU reductions over tiny axes are slow in the solvers' hot loops
    theta_sq = rotvec[..., 0] ** 2 + rotvec[..., 1] ** 2 + rotvec[..., 2] ** 2
    small = theta_sq < _SMALL
    theta_safe = jnp.sqrt(jnp.where(small, 1.0, theta_sq))
    half = 0.5 * theta_safe
    # sin(θ/2)/θ and cos(θ/2), with their Taylor series at θ = 0.
    sinc_half = jnp.where(small, 0.5 - theta_sq / 48.0, jnp.sin(half) / theta_safe)
    w = jnp.where(small, 1.0 - theta_sq / 8.0, jnp.cos(half))
    return jnp.concatenate([w[..., None], sinc_half[..., None] * rotvec], axis=-1)


def rotvec_from_quat(quat: jnp.ndarray) -> jnp.ndarray:
    """Rotation vector `(…,3)` of a unit quaternion `(…,4)`, angle in [0, π].

    The quaternion's sign is chosen with w ≥ 0, so q and -q give the same vector; at angle π
    the axis direction follows the sign of the stored vector part.
    """
    quat = jnp.asarray(quat)
    sign = jnp.where(quat[..., :1] < 0, -1.0, 1.0)
    q = quat * sign
    w = q[..., 0]
    xyz = q[..., 1:]
    n_sq = xyz[..., 0] ** 2 + xyz[..., 1] ** 2 + xyz[..., 2] ** 2
    small = n_sq < _SMALL
    n_safe = jnp.sqrt(jnp.where(small, 1.0, n_sq))
    w_safe = jnp.where(small, w, 1.0)
    # angle = 2 atan2(|v|, w); factor = angle / |v|, Taylor at |v| → 0: 2/w (1 - |v|²/(3w²)).
    factor = jnp.where(
        small,
        2.0 / w_safe - (2.0 / 3.0) * n_sq / w_safe**3,
        2.0 * jnp.arctan2(n_safe, w) / n_safe,
    )
    return factor[..., None] * xyz


def quat_multiply(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Hamilton product a ⊗ b, so that R(a ⊗ b) = R(a) R(b)."""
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


def quat_conjugate(q: jnp.ndarray) -> jnp.ndarray:
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def matrix_from_quat(q: jnp.ndarray) -> jnp.ndarray:
    """Rotation matrix `(…,3,3)` of a unit quaternion `(…,4)` (polynomial, smooth everywhere)."""
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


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
