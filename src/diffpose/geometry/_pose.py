"""Rigid transforms (SE(3)) as an equinox pytree with leading batch axes."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.core
import jax.numpy as jnp
import numpy as np

from . import so3 as _so3


class Pose(eqx.Module):
    """A rigid transform mapping body coordinates to world coordinates.

    `p_world = R @ p_body + t`. The thesis' eq. 3 writes the same map with `[R]^T`; diffpose
    stores the world-from-body rotation `R` itself.

    The rotation is stored as a unit quaternion `quaternion_wxyz (…,4)` (scalar first) and the
    translation as `translation_mm (…,3)`. Any number of leading batch axes is allowed (one
    pose per frame, per body, …); methods broadcast over them. Construct with
    [`Pose.from_rotvec`][diffpose.Pose.from_rotvec], [`Pose.from_matrix`][diffpose.Pose.from_matrix]
    or [`Pose.identity`][diffpose.Pose.identity].
    """

    quaternion_wxyz: jnp.ndarray
    translation_mm: jnp.ndarray

    def __init__(self, quaternion_wxyz, translation_mm):
        q = jnp.asarray(quaternion_wxyz)
        t = jnp.asarray(translation_mm)
        if q.shape[-1:] != (4,) or t.shape[-1:] != (3,) or q.shape[:-1] != t.shape[:-1]:
            raise ValueError(
                "Pose needs quaternion_wxyz (...,4) and translation_mm (...,3) with the same "
                f"batch shape; got {q.shape} and {t.shape}."
            )
        dtype = jnp.result_type(q, t, jnp.float32)
        self.quaternion_wxyz = q.astype(dtype)
        self.translation_mm = t.astype(dtype)

    # --- constructors -------------------------------------------------------------------------
    @classmethod
    def identity(cls, batch_shape: tuple[int, ...] = (), dtype=None) -> "Pose":
        """Identity poses of `batch_shape` (default dtype: JAX's default float)."""
        dtype = dtype or jnp.zeros(()).dtype
        q = jnp.zeros(batch_shape + (4,), dtype).at[..., 0].set(1.0)
        return cls(q, jnp.zeros(batch_shape + (3,), dtype))

    @classmethod
    def from_rotvec(cls, rotvec, translation_mm) -> "Pose":
        """From a rotation vector `(…,3)` (axis × angle, radians) and a translation `(…,3)` mm."""
        rotvec = jnp.asarray(rotvec, dtype=jnp.result_type(rotvec, jnp.float32))
        translation_mm = jnp.asarray(translation_mm, dtype=rotvec.dtype)
        rotvec, translation_mm = jnp.broadcast_arrays(rotvec, translation_mm)
        return cls(_so3.quat_from_rotvec(rotvec), translation_mm)

    @classmethod
    def from_matrix(cls, matrix) -> "Pose":
        """From homogeneous transforms `(…,4,4)` (or `(…,3,4)`), world-from-body.

        The 3×3 block must be a rotation (orthonormal, determinant +1) to within 1e-6; it is not
        re-orthonormalised silently. Checked when the input is concrete (not under `jit`).
        """
        m = jnp.asarray(matrix, dtype=jnp.result_type(matrix, jnp.float32))
        if m.shape[-2:] not in ((4, 4), (3, 4)):
            raise ValueError(f"Pose.from_matrix needs (...,4,4) or (...,3,4); got {m.shape}.")
        rot = m[..., :3, :3]
        if not isinstance(rot, jax.core.Tracer):
            r = np.asarray(rot, dtype=np.float64)
            if not np.all(np.isfinite(np.asarray(m))):
                raise ValueError("Pose.from_matrix: the matrix contains NaN or inf.")
            err = np.abs(np.einsum("...ji,...jk->...ik", r, r) - np.eye(3)).max(initial=0.0)
            tol = 1e-6 if m.dtype == np.float64 else 1e-4
            if err > tol or np.any(np.linalg.det(r) < 0):
                raise ValueError(
                    "Pose.from_matrix: the 3x3 block is not a proper rotation "
                    f"(max |R^T R - I| = {err:.2e}, or determinant < 0). If it comes from a "
                    "file written in row-major order with the translation in the last row "
                    "(XMALab exports), transpose it first."
                )
        return cls(_so3.quat_from_matrix(rot), m[..., :3, 3])

    # --- accessors ----------------------------------------------------------------------------
    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.translation_mm.shape[:-1]

    @property
    def rotvec(self) -> jnp.ndarray:
        """Rotation vector `(…,3)`, radians, angle in [0, π]."""
        return _so3.rotvec_from_quat(self.quaternion_wxyz)

    def rotation_matrix(self) -> jnp.ndarray:
        return _so3.matrix_from_quat(self.quaternion_wxyz)

    def as_matrix(self) -> jnp.ndarray:
        """Homogeneous transform `(…,4,4)`, world-from-body."""
        r = self.rotation_matrix()
        top = jnp.concatenate([r, self.translation_mm[..., :, None]], axis=-1)
        bottom = jnp.broadcast_to(
            jnp.array([0.0, 0.0, 0.0, 1.0], dtype=r.dtype), self.batch_shape + (1, 4)
        )
        return jnp.concatenate([top, bottom], axis=-2)

    # --- group operations ---------------------------------------------------------------------
    def apply(self, points) -> jnp.ndarray:
        """Map points from the body frame to the world frame.

        - unbatched pose: `points` of any shape `(…,3)`;
        - batched pose (batch shape `B`) and `points (n,3)`: the same body points for every
          pose, giving `(*B, n, 3)` (e.g. a body's markers over a sequence);
        - batched pose and `points (*B, *extra, 3)`: matched per pose (one point per pose is
          `(*B, 1, 3)`).
        """
        points = jnp.asarray(points)
        batch = self.batch_shape
        r = self.rotation_matrix()
        t = self.translation_mm
        if batch and points.ndim == 2:
            points = jnp.broadcast_to(points, batch + points.shape)
        extra = points.ndim - 1 - len(batch)
        if extra < 0 or points.shape[: len(batch)] != batch:
            raise ValueError(
                f"Pose.apply: points of shape {points.shape} do not match the pose's batch "
                f"shape {batch}: pass (n, 3) shared points or (*batch, ..., 3)."
            )
        idx = (Ellipsis,) + (None,) * extra
        r = r[idx + (slice(None), slice(None))]
        t = t[idx + (slice(None),)]
        return jnp.einsum("...ij,...j->...i", r, points) + t

    def compose(self, other: "Pose") -> "Pose":
        """`self ∘ other`: apply `other` first, then `self`."""
        q = _so3.quat_multiply(self.quaternion_wxyz, other.quaternion_wxyz)
        t = (
            jnp.einsum("...ij,...j->...i", self.rotation_matrix(), other.translation_mm)
            + self.translation_mm
        )
        return Pose(q, t)

    def inverse(self) -> "Pose":
        q = _so3.quat_conjugate(self.quaternion_wxyz)
        t = -jnp.einsum("...ij,...j->...i", _so3.matrix_from_quat(q), self.translation_mm)
        return Pose(q, t)

    def retract(self, delta) -> "Pose":
        """`Pose(exp(δω) R, t + δt)` for a tangent `delta (…,6) = (δω, δt)`.

        The rotation increment is a world-frame rotation vector applied about the body origin;
        this is the parametrisation of every solver and of `PoseFit.covariance`.
        """
        delta = jnp.asarray(delta)
        dq = _so3.quat_from_rotvec(delta[..., :3])
        return Pose(_so3.quat_multiply(dq, self.quaternion_wxyz),
                    self.translation_mm + delta[..., 3:])

    def local(self, other: "Pose") -> jnp.ndarray:
        """Inverse of `retract`: the tangent `(…,6)` that takes `self` to `other`."""
        dq = _so3.quat_multiply(other.quaternion_wxyz, _so3.quat_conjugate(self.quaternion_wxyz))
        return jnp.concatenate(
            [_so3.rotvec_from_quat(dq), other.translation_mm - self.translation_mm], axis=-1
        )

    def __getitem__(self, index) -> "Pose":
        return Pose(self.quaternion_wxyz[index], self.translation_mm[index])

    def __len__(self) -> int:
        if not self.batch_shape:
            raise TypeError("len() of an unbatched Pose")
        return self.batch_shape[0]
