"""Shared synthetic scenes and error metrics for the benchmark and the experiments.

Only the public `diffpose` API is used. A scene is a bead layout, random uniformly
distributed orientations (normalised 4-D Gaussians = uniform unit quaternions), translations
near a fixed source distance, a `from_sid` geometry and Gaussian centroid noise in pixels.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

import diffpose as dp

# name -> (SID mm, body distance from the focus mm, pixel spacing mm, (rows, cols))
SCENES = {
    "bench": (1000.0, 700.0, 0.2, (1000, 1000)),
    "knee": (1100.0, 750.0, 0.2, (1000, 1000)),
}

DOF_WORLD = ("rot_x", "rot_y", "rot_z", "t_x", "t_y", "t_z")
DOF_DET = ("rot_u", "rot_v", "rot_out", "t_u", "t_v", "t_out")

ROT_TOL_DEG = 2.0
TRANS_TOL_MM = 5.0


def bead_layout(n=8, cube_mm=50.0, seed=0):
    """`n` beads uniform in a `cube_mm` cube centred on the body origin (seeded)."""
    rng = np.random.default_rng(seed)
    return rng.uniform(-cube_mm / 2, cube_mm / 2, size=(n, 3))


def layout_quality(markers):
    """Singular-value ratios (s2/s1, s3/s1) of the centred layout: small s3/s1 = near
    coplanar, small s2/s1 = near collinear."""
    m = np.asarray(markers, float)
    s = np.linalg.svd(m - m.mean(0), compute_uv=False)
    return s[1] / s[0], s[2] / s[0]


def well_spread_layout(n=8, cube_mm=50.0, seed=0, min_ratio=0.3, max_tries=10_000):
    """The first seed-generated layout (from `seed` on) whose every prefix of >= 4 beads has
    both singular-value ratios >= `min_ratio` (neither near-coplanar nor near-collinear).
    Returns `(markers, seed_used)`."""
    for s in range(seed, seed + max_tries):
        m = bead_layout(n, cube_mm, s)
        if all(min(layout_quality(m[:k])) >= min_ratio for k in range(4, n + 1)):
            return m, s
    raise RuntimeError("no well-spread layout found")


def make_body(markers):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", dp.CoplanarMarkersWarning)
        return dp.RigidBody(np.asarray(markers, np.float64), 0.5)


def random_quaternions(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1.0
    return q


@dataclass
class Scene:
    body: dp.RigidBody
    geometry: dp.XrayGeometry
    true_pose: dp.Pose
    pixels: np.ndarray       # (T, n, 2) noisy
    clean: np.ndarray        # (T, n, 2) noise-free
    sigma: float


def make_scene(markers, frames, sigma, seed=1, scene="bench", xy_mm=20.0, z_jitter_mm=10.0,
               noise_seed=None):
    """Poses from `seed`; the noise from the same stream, or from `noise_seed` if given."""
    sid, dist, spacing, shape = SCENES[scene]
    rng = np.random.default_rng(seed)
    geometry = dp.XrayGeometry.from_sid(sid, spacing, shape)
    body = make_body(markers)
    q = random_quaternions(rng, frames)
    t = np.column_stack([
        rng.uniform(-xy_mm, xy_mm, frames),
        rng.uniform(-xy_mm, xy_mm, frames),
        dist + rng.uniform(-z_jitter_mm, z_jitter_mm, frames),
    ])
    pose = dp.Pose(q, t)
    clean = np.asarray(dp.project(geometry, pose.apply(body.markers_mm)))
    noise_rng = rng if noise_seed is None else np.random.default_rng(noise_seed)
    pixels = clean + sigma * noise_rng.normal(size=clean.shape)
    return Scene(body, geometry, pose, pixels, clean, float(sigma))


def camera_matrix(geometry):
    f = np.asarray(geometry.focal_length_px(), float)
    c = np.asarray(geometry.principal_point_px, float)
    return np.array([[f[0], 0.0, c[0]], [0.0, f[1], c[1]], [0.0, 0.0, 1.0]])


def pose_errors(true_pose, est_q, est_t):
    """Tangent errors `(T, 6)` (world rotvec of R_est R_trueᵀ, then t_est - t_true), the
    rotation angle error (deg) and the translation error norm (mm). NaN poses give NaN."""
    est = dp.Pose(np.asarray(est_q, float), np.asarray(est_t, float))
    err = np.asarray(true_pose.local(est))
    rot_deg = np.degrees(np.linalg.norm(err[:, :3], axis=1))
    trans_mm = np.linalg.norm(err[:, 3:], axis=1)
    return err, rot_deg, trans_mm


def correct_mask(rot_deg, trans_mm):
    with np.errstate(invalid="ignore"):
        return np.isfinite(rot_deg) & np.isfinite(trans_mm) & (rot_deg < ROT_TOL_DEG) & (
            trans_mm < TRANS_TOL_MM)


def detector_block(geometry):
    f = np.asarray(geometry.detector_frame(), float)
    big = np.zeros((6, 6))
    big[:3, :3] = f
    big[3:, 3:] = f
    return big


def efficiency(err, bound, good, geometry):
    """Per-DOF `sqrt(mean(err_k²) / mean(CRLB_kk))` over `good` frames, on world axes and on
    detector axes (u, v, out-of-plane), with its standard error (delta method over frames).

    Returns a dict: `world`, `det` (efficiencies, (6,)), `world_se`, `det_se`, and
    `rmse_world`, `rmse_det`, `crlb_world`, `crlb_det` (root mean squares, rad / mm)."""
    e = err[good]
    b = bound[good]
    big = detector_block(geometry)
    e_det = e @ big.T
    b_det = np.einsum("ij,tjk,lk->til", big, b, big)
    out = {}
    for key, ee, bb in (("world", e, b), ("det", e_det, b_det)):
        a = ee**2
        c = np.diagonal(bb, axis1=1, axis2=2)
        n = max(len(a), 1)
        r = a.mean(0) / c.mean(0)
        se_r = np.std(a - r * c, axis=0) / np.sqrt(n) / c.mean(0)
        out[key] = np.sqrt(r)
        out[key + "_se"] = se_r / (2 * np.sqrt(r))
        out["rmse_" + key] = np.sqrt(a.mean(0))
        out["crlb_" + key] = np.sqrt(c.mean(0))
    return out


def fmt_table(headers, rows, markdown=False):
    cells = [[str(h) for h in headers]] + [[str(c) for c in r] for r in rows]
    if markdown:
        lines = ["| " + " | ".join(cells[0]) + " |",
                 "|" + "|".join("---" for _ in headers) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in cells[1:]]
        return "\n".join(lines)
    w = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    def line(r):
        return "  ".join(c.rjust(w[i]) if i else c.ljust(w[i]) for i, c in enumerate(r))
    sep = "  ".join("-" * x for x in w)
    return "\n".join([line(cells[0]), sep] + [line(r) for r in cells[1:]])
