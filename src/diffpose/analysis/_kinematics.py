"""Joint kinematics from two bodies' poses: relative poses and Cardan angles."""

from __future__ import annotations

from typing import cast

import jax.numpy as jnp

from ..geometry import Pose

_AXES = {"x": 0, "y": 1, "z": 2}
_TAIT_BRYAN = ("xyz", "xzy", "yxz", "yzx", "zxy", "zyx")


def relative_pose(reference: Pose, moving: Pose) -> Pose:
    """The pose of `moving` expressed in `reference`'s body frame: `reference⁻¹ ∘ moving`.

    With the tibia as `reference` and the femur as `moving` this is the femur-relative-to-tibia
    transform whose translation (mm) and `cardan_angles` (rad) are the joint's six DOFs.
    Both may be batched (broadcasting over leading axes).
    """
    if not isinstance(reference, Pose) or not isinstance(moving, Pose):
        raise TypeError("relative_pose(reference: Pose, moving: Pose)")
    return reference.inverse().compose(moving)


def cardan_angles(pose_or_rotation, sequence: str = "xyz") -> jnp.ndarray:
    """Decompose rotations into Cardan (Tait–Bryan) angles `(…,3)`, radians.

    Intrinsic (rotating-axes) convention: for `sequence = "abc"` the rotation is
    `R = R_a(θ1) R_b(θ2) R_c(θ3)`, i.e. first about the body's `a` axis, then about the
    rotated `b`, then about the twice-rotated `c`. With the knee's medial-lateral axis as x this
    is flexion (θ1), ab/adduction (θ2) and internal/external rotation (θ3) for "xyz". The middle
    angle is in [-π/2, π/2]; at ±π/2 (gimbal lock) the first and third are not separable and
    the first is returned as their combination.

    `pose_or_rotation` is a `Pose` (its rotation is used) or rotation matrices `(…,3,3)`.
    """
    if not isinstance(sequence, str) or sequence.lower() not in _TAIT_BRYAN:
        raise ValueError(f"cardan_angles: sequence must be one of {_TAIT_BRYAN}; got "
                         f"{sequence!r}.")
    if isinstance(pose_or_rotation, Pose):
        r = pose_or_rotation.rotation_matrix()
    else:
        r = jnp.asarray(pose_or_rotation)
        if r.shape[-2:] != (3, 3):
            raise ValueError(f"cardan_angles: rotation matrices must be (..., 3, 3); got "
                             f"{r.shape}.")
    i, j, k = (_AXES[a] for a in sequence.lower())
    # +1 for cyclic (even) permutations of xyz, -1 for the others.
    e = 1.0 if (j - i) % 3 == 1 else -1.0
    s2 = jnp.clip(e * r[..., i, k], -1.0, 1.0)
    theta2 = jnp.arcsin(s2)
    theta1 = jnp.arctan2(-e * r[..., j, k], r[..., k, k])
    theta3 = jnp.arctan2(-e * r[..., i, j], r[..., i, i])
    return jnp.stack([theta1, theta2, theta3], axis=-1)


def rotation_from_cardan(angles, sequence: str = "xyz") -> jnp.ndarray:
    """Inverse of `cardan_angles`: rotation matrices `(…,3,3)` from angles `(…,3)`."""
    if not isinstance(sequence, str) or sequence.lower() not in _TAIT_BRYAN:
        raise ValueError(f"rotation_from_cardan: sequence must be one of {_TAIT_BRYAN}.")
    angles = jnp.asarray(angles)
    out = None
    for axis, theta in zip(sequence.lower(), jnp.moveaxis(angles, -1, 0)):
        c, s = jnp.cos(theta), jnp.sin(theta)
        one, zero = jnp.ones_like(c), jnp.zeros_like(c)
        if axis == "x":
            m = [[one, zero, zero], [zero, c, -s], [zero, s, c]]
        elif axis == "y":
            m = [[c, zero, s], [zero, one, zero], [-s, zero, c]]
        else:
            m = [[c, -s, zero], [s, c, zero], [zero, zero, one]]
        m = jnp.stack([jnp.stack(row, -1) for row in m], -2)
        out = m if out is None else jnp.einsum("...ij,...jk->...ik", out, m)
    return cast(jnp.ndarray, out)  # three axes: never None
