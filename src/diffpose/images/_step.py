"""The per-frame registration step of the tracking loop: all bodies of one frame in one call.

The tracking loop is sequential (each frame's search windows come from the previous poses), so
its cost per frame is dominated by dispatch overhead, not arithmetic. This module compiles one
small function per (number of bodies, markers per body) that refines every body's pose from a
warm start by damped Gauss–Newton (the same unrolled model as `solve_sequence`, see
`diffpose.estimate._camera`) and returns everything the host needs for the failure tests and
the next prediction. The final, reported fit is `solve_sequence` over the whole track.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..estimate import Camera, gauss_newton, linearise
from ..geometry import Pose, XrayGeometry
from ..geometry.so3 import rotation_entries


@functools.partial(jax.jit, static_argnames=("steps",))
def _step(markers, cam, packed, *, steps):
    """`markers (B,N,3)`; `packed (B, 7 + 3N)`: quaternion, translation, pixels, weights.
    Returns `(B, 17 + 4N)`: quaternion, translation, R (row-major), world markers, cost,
    per-marker reprojection distance. Packing keeps it to one transfer each way."""
    n = markers.shape[1]

    def one(m, row):
        q, t = row[:4], row[4:7]
        px = row[7:7 + 2 * n].reshape(n, 2)
        w = row[7 + 2 * n:]
        ok = jnp.sum(w) >= 4
        px = jnp.where(w[:, None] > 0, px, cam.pp)
        pose, cost = gauss_newton(Pose(q / jnp.linalg.norm(q), t), m, px, w, cam, steps)
        lin = linearise(pose, m, px, w, cam)
        r = jnp.stack([jnp.stack(row) for row in rotation_entries(pose.quaternion_wxyz)])
        world = m @ r.T + pose.translation_mm
        res = jnp.sqrt(lin.ru * lin.ru + lin.rv * lin.rv)
        return jnp.concatenate([pose.quaternion_wxyz, pose.translation_mm, r.ravel(),
                                world.ravel(), jnp.where(ok, cost, jnp.inf)[None], res])

    return jax.vmap(one)(markers, packed)


class FrameSolver:
    """Host-side wrapper: numpy in, numpy out, one compiled dispatch per call."""

    def __init__(self, markers_list, geometry: XrayGeometry, steps: int = 6):
        self.num_markers = [int(m.shape[0]) for m in markers_list]
        nmax = max(self.num_markers)
        b = len(markers_list)
        mk = np.zeros((b, nmax, 3))
        self.exists = np.zeros((b, nmax), bool)
        for i, m in enumerate(markers_list):
            mk[i, : m.shape[0]] = np.asarray(m, np.float64)
            # padding: copies of the first marker, weight 0 (keeps the arithmetic finite)
            mk[i, m.shape[0]:] = np.asarray(m, np.float64)[0]
            self.exists[i, : m.shape[0]] = True
        self.markers = jnp.asarray(mk)
        self.cam = Camera.from_geometry(geometry, jnp.float64)
        self.frame = np.asarray(self.cam.frame)
        self.source = np.asarray(self.cam.source)
        self.pp = np.asarray(self.cam.pp)
        self.f = np.asarray(self.cam.f)
        self.steps = int(steps)
        self.shape = (b, nmax)

    def solve(self, quat, trans, pixels, weights):
        """Refine every body's pose. Returns `(quat, trans, R, world_markers, cost, |res|)`
        as numpy arrays; `cost` is `inf` for a body with fewer than 4 weighted markers."""
        b, n = self.shape
        packed = np.concatenate([quat, trans, pixels.reshape(b, 2 * n), weights], axis=1)
        out = np.asarray(_step(self.markers, self.cam, packed, steps=self.steps))
        return (out[:, :4], out[:, 4:7], out[:, 7:16].reshape(b, 3, 3),
                out[:, 16:16 + 3 * n].reshape(b, n, 3), out[:, 16 + 3 * n],
                out[:, 17 + 3 * n:])

    def project(self, points):
        """Host-side projection of world points `(…,3)`: `(pixels (…,2), depth (…,))`, NaN
        pixels on or behind the source.

        `diffpose.geometry.projection.project_points` in NumPy: the tracking loop projects a
        few predicted beads per body and frame, with shapes that change as beads come and go;
        eager JAX would dispatch ~10 operations per call and compile each for every new shape
        (0.4 s measured), NumPy takes microseconds. Tested against the kernel in
        `tests/test_projection.py`."""
        c = (np.asarray(points) - self.source) @ self.frame.T
        z = c[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            px = self.pp + self.f * c[..., :2] / z[..., None]
        px = np.where((z > 1e-3)[..., None], px, np.nan)
        return px, z
