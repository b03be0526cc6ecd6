"""The log-probability of `sample_posterior`: one frame's pose (and optionally geometry)
posterior as a jit-compiled JAX function of the walkers, compiled once per shape."""

from __future__ import annotations

import math
from typing import cast

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..calibrate import BASE_NAMES, Reference
from ..estimate import MIN_DEPTH_MM, usum
from ..geometry import Pose
from ..geometry.so3 import quat_from_rotvec_entries as _q_from_rotvec
from ..geometry.so3 import quat_multiply_entries as _q_mul
from ..geometry.so3 import rotation_entries
from ..geometry.so3 import rotvec_from_quat_entries as _rotvec_from_q


# Written as scalar-component arithmetic on `(n,)` marker arrays with unrolled sums, like the
# solvers' `_camera.py`: XLA's CPU backend runs reductions and matrix products over tiny axes
# far slower than the same sums as elementwise additions, and per call this function is only
# a few microseconds of arithmetic next to emcee's own cost.
def _whiten(low_inv, d):
    """`L⁻¹ d` for a constant matrix and a list of scalars, unrolled."""
    k = len(d)
    return [sum(low_inv[i, j] * d[j] for j in range(k)) for i in range(k)]


def _quat_tuple(q):
    return tuple(q[i] for i in range(4))


class _Model(eqx.Module):
    """One frame's data of the log-probability: array leaves (the fitted pose, markers,
    pixels, weights, σ, the geometry and the priors) are traced arguments of the compiled
    functions, so another frame of the same shape reuses them; `calib_index` and which priors
    are present (`None` leaves) are the structure that selects an executable."""

    base: Pose
    markers: jnp.ndarray  # (n, 3)
    pixels: jnp.ndarray  # (n, 2), 0 where not visible
    weights: jnp.ndarray  # (n,)
    inv_var: jnp.ndarray  # 1 / σ²
    ref: Reference  # the geometry the increments θ are taken about
    prior_mean: Pose | None
    prior_whiten: jnp.ndarray | None  # (6, 6) L⁻¹ of the pose prior
    calib_mean: Reference | None
    calib_whiten: jnp.ndarray | None  # (p, p)
    calib_index: tuple[int, ...] = eqx.field(static=True)

    def _pose(self, x):
        q = _q_mul(_q_from_rotvec(x[0], x[1], x[2]), _quat_tuple(self.base.quaternion_wxyz))
        t = [self.base.translation_mm[k] + x[3 + k] for k in range(3)]
        return q, t

    def _theta(self, x):
        theta = [jnp.zeros((), x.dtype)] * len(BASE_NAMES)
        for k, i in enumerate(self.calib_index):
            theta[i] = x[6 + k]
        return theta

    def _camera(self, x):
        """Trial source, world-from-detector rotation entries, principal point, focal lengths."""
        ref = self.ref
        theta = self._theta(x)
        source = [ref.source[k] + theta[k] for k in range(3)]
        rd = rotation_entries(_q_from_rotvec(theta[3], theta[4], theta[5]))
        rot = [[sum(rd[i][k] * ref.rotation[k, j] for k in range(3)) for j in range(3)]
               for i in range(3)]
        pp = [ref.principal_point[k] + theta[6 + k] for k in range(2)]
        sid = ref.sid + theta[8]
        return theta, source, rot, rd, pp, [sid / ref.spacing[0], sid / ref.spacing[1]]

    def world_pose(self, x):
        """The world-from-body pose `(q, t)` of one walker: the camera-riding pose
        `base.retract(y)` carried by the rigid motion `M(θ)` that takes the given camera (source,
        detector axes) to the trial one, `M(p) = s' + R_δ (p - s)`."""
        q, t = self._pose(x)
        if not self.calib_index:
            return q, t
        theta, source, _, rd, _, _ = self._camera(x)
        s0 = [self.ref.source[k] for k in range(3)]
        d = [t[k] - s0[k] for k in range(3)]
        tw = [source[i] + sum(rd[i][k] * d[k] for k in range(3)) for i in range(3)]
        qd = _q_from_rotvec(theta[3], theta[4], theta[5])
        return _q_mul(qd, q), tw

    def residuals(self, x):
        """Weighted reprojection residuals `(ru, rv)` `(n,)` of one walker, and whether every
        visible marker is in front of the source.

        The pose rides on the camera (`world_pose`), so the source and detector rotation drop
        out: `(M(p) - s') R' = (p - s) R_ref`. Only the intrinsics (principal point, SID) of the
        trial geometry enter the images; the gauge parameters are fixed by their prior alone and
        reach the world pose through `M(θ)`, which keeps the posterior free of the curved ridge
        that a rigid camera motion against fixed world poses would trace.
        """
        q, t = self._pose(x)
        r = rotation_entries(q)
        _, _, _, _, pp, f = self._camera(x)
        # Per-walker values are computed once: without the barrier XLA fuses them into the
        # per-marker loop and recomputes the rotation for every marker (~5x slower, measured).
        r, t, pp, f = jax.lax.optimization_barrier((r, t, pp, f))
        b = [self.markers[:, k] for k in range(3)]
        ref = self.ref
        d = [r[k][0] * b[0] + r[k][1] * b[1] + r[k][2] * b[2] + (t[k] - ref.source[k])
             for k in range(3)]
        rot = ref.rotation
        c = [d[0] * rot[0, j] + d[1] * rot[1, j] + d[2] * rot[2, j] for j in range(3)]
        front = c[2] > MIN_DEPTH_MM
        iz = 1.0 / jnp.where(front, c[2], 1.0)
        w = self.weights
        ru = (pp[0] + f[0] * c[0] * iz - self.pixels[:, 0]) * w
        rv = (pp[1] + f[1] * c[1] * iz - self.pixels[:, 1]) * w
        bad = usum(jnp.where(front | (w == 0), 0.0, 1.0))
        return ru, rv, bad == 0

    def prior_residuals(self, x):
        """Whitened prior offsets (a list of scalars; empty for flat priors and no geometry)."""
        out = []
        if self.prior_mean is not None:
            q, t = self.world_pose(x)
            qm = _quat_tuple(self.prior_mean.quaternion_wxyz)
            dq = _q_mul(q, (qm[0], -qm[1], -qm[2], -qm[3]))
            d = list(_rotvec_from_q(dq)) + [t[k] - self.prior_mean.translation_mm[k]
                                            for k in range(3)]
            out += _whiten(self.prior_whiten, d)
        if self.calib_index:
            theta, source, _, _, pp, _ = self._camera(x)
            m = cast(Reference, self.calib_mean)  # set whenever calib_index is
            # rotation offset from the prior's detector: exp(δω) R_ref R_mᵀ
            c_rot = self.ref.rotation @ m.rotation.T
            rd = _q_from_rotvec(theta[3], theta[4], theta[5])
            rc = [[sum(rotation_entries(rd)[i][k] * c_rot[k, j] for k in range(3))
                   for j in range(3)] for i in range(3)]
            phi = ([source[k] - m.source[k] for k in range(3)] + list(_rotvec_from_matrix(rc))
                   + [pp[k] - m.principal_point[k] for k in range(2)]
                   + [self.ref.sid + theta[8] - m.sid])
            out += _whiten(self.calib_whiten, [phi[i] for i in self.calib_index])
        return out

    def log_prob(self, x):
        ru, rv, ok = self.residuals(x)
        lp = -0.5 * self.inv_var * usum(ru * ru + rv * rv)
        for e in self.prior_residuals(x):
            lp = lp - 0.5 * e * e
        # the tangent chart is one-to-one only for rotation increments below π
        ok = ok & (x[0] ** 2 + x[1] ** 2 + x[2] ** 2 < (0.9 * math.pi) ** 2) & jnp.isfinite(lp)
        return jnp.where(ok, lp, -jnp.inf)

    def whitened(self, x):
        """All residuals in σ units `(2n + priors,)`: the log-posterior is `-½ |·|²`."""
        ru, rv, _ = self.residuals(x)
        s = jnp.sqrt(self.inv_var)
        extra = self.prior_residuals(x)
        parts = [s * ru, s * rv] + ([jnp.stack(extra)] if extra else [])
        return jnp.concatenate(parts)


def _rotvec_from_matrix(m):
    """Rotation vector of a rotation given as nested-list entries (near identity: via the
    quaternion, which is accurate and NaN-safe there)."""
    w = 0.5 * jnp.sqrt(jnp.maximum(1.0 + m[0][0] + m[1][1] + m[2][2], 1e-30))
    iw = 0.25 / w
    q = (w, (m[2][1] - m[1][2]) * iw, (m[0][2] - m[2][0]) * iw, (m[1][0] - m[0][1]) * iw)
    return _rotvec_from_q(q)


@eqx.filter_jit
def _world_tangents(model: _Model, x):
    """World-frame pose tangents `(S, 6)` about `model.base` of walker positions `(S, d)`."""
    def one(xi):
        q, t = model.world_pose(xi)
        qb = _quat_tuple(model.base.quaternion_wxyz)
        dq = _q_mul(q, (qb[0], -qb[1], -qb[2], -qb[3]))
        return jnp.stack(list(_rotvec_from_q(dq)) + [t[k] - model.base.translation_mm[k]
                                                      for k in range(3)])
    return jax.vmap(one)(x)


@eqx.filter_jit
def _laplace_information(model: _Model, dim: int):
    """Gauss–Newton information `(d, d)` of the log-posterior at x = 0."""
    jac = jax.jacfwd(model.whitened)(jnp.zeros(dim, model.markers.dtype))
    return jac.T @ jac




@eqx.filter_jit
def _world_jacobian(model: _Model, dim: int):
    """`∂ world tangent / ∂ x` `(6, d)` at x = 0: carries the Laplace covariance of the
    sampler's coordinates (pose riding on the camera, geometry) to the world pose."""
    return jax.jacfwd(lambda x: _world_tangents(model, x[None])[0])(
        jnp.zeros(dim, model.markers.dtype))


_MAX_EXECUTABLES = 64
_EXECUTABLES: dict = {}  # (model structure, leaf shapes, dim, walkers) -> compiled executable


def _batched_log_prob(unravel, x, data):
    return jax.vmap(unravel(data).log_prob)(x)


class _LogProb:
    """Host-side callable for emcee: `(W, d)` NumPy in, `(W,)` NumPy out.

    The frame's `_Model` is flattened into one float64 vector (`ravel_pytree`), put on the
    device once, and passed as the second argument of an ahead-of-time compiled executable
    (`jax.jit(f).lower(x, data).compile()`), one per batch size. The executables are cached
    across calls, keyed by the model's structure and leaf shapes (number of beads, which priors,
    which calibration parameters) and the batch size: another frame of the same shape compiles
    nothing. One flat argument rather than the model's eleven leaves keeps the per-call cost
    (emcee calls this 3,000-4,000 times per chain) within ~2 µs of closing over the model as
    constants (measured), while the constant version had to be compiled for every frame.
    """

    def __init__(self, model: _Model, dim: int):
        from jax.flatten_util import ravel_pytree

        flat, self._unravel = ravel_pytree(model)
        leaves = jax.tree_util.tree_leaves(model)
        self._key = (jax.tree_util.tree_structure(model),
                     tuple((leaf.shape, str(leaf.dtype)) for leaf in leaves), dim)
        self._data = jax.device_put(flat)
        self._dim = dim
        self._local = {}

    def compile(self, size: int):
        """The executable for `size` walkers (compiled on first request, process-wide)."""
        exe = self._local.get(size)
        if exe is not None:
            return exe
        key = self._key + (size,)
        exe = _EXECUTABLES.get(key)
        if exe is None:
            if len(_EXECUTABLES) >= _MAX_EXECUTABLES:  # drop the oldest shape
                _EXECUTABLES.pop(next(iter(_EXECUTABLES)))
            unravel = self._unravel
            fn = jax.jit(lambda x, data: _batched_log_prob(unravel, x, data))
            exe = _EXECUTABLES[key] = fn.lower(
                jax.ShapeDtypeStruct((size, self._dim), jnp.float64),
                jax.ShapeDtypeStruct(self._data.shape, self._data.dtype)).compile()
        self._local[size] = exe
        return exe

    def __call__(self, x):
        x = np.ascontiguousarray(x, np.float64)  # a strided array takes a slow transfer path
        exe = self._local.get(x.shape[0]) or self.compile(x.shape[0])
        return np.asarray(exe(x, self._data))


def _cache_size() -> int:
    """Number of compiled log-probability executables held (for tests and benchmarks)."""
    return len(_EXECUTABLES)
