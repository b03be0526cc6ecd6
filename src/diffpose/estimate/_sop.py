"""Global initialisation from the 2D points alone: scaled-orthographic hypotheses.

Under scaled orthographic projection (SOP, the first step of DeMenthon & Davis' POSIT), the
centred ray slopes of the markers satisfy `x_i = s r1·(P_i - c)`, `y_i = s r2·(P_i - c)`, where
`r1, r2` are the first two rows of the camera-from-body rotation and `s = 1/depth`. The body
is expressed on its principal axes `(e_a, e_b, e_c)` (largest spread first, computed once per
body), and the two rows are found by a 3×3 weighted linear regression over the visible
markers (diagonal when all are visible).

Only the in-plane block `B` (the coefficients on `e_a, e_b`) is trusted: it is well determined
for any non-collinear layout. The coefficients on `e_c` follow from requiring the two rows to
be orthogonal with equal norm: `B Bᵀ + c cᵀ = s² I` gives `s² = λ_max(B Bᵀ)` and
`c = ±√(λ_max - λ_min) v_min`. The two signs are the two mirror hypotheses (exactly the planar
POSIT ambiguity of Oberkampf, DeMenthon & Davis 1996). Both are refined by Gauss–Newton and
compared on all markers; for well spread 3D layouts the wrong mirror has a far larger cost,
for near-planar layouts both may fit, which the solver reports as `AMBIGUOUS`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..geometry import Pose
from ..geometry import so3 as _so3
from ._camera import Camera, _cholesky_factor, _cholesky_substitute, usum


def body_axes(markers):
    """Principal axes `(3,3)` (columns, largest spread first, right-handed) of a body.

    Computed once per body (not per frame), with LAPACK's symmetric eigen-solver.
    """
    d = markers - jnp.mean(markers, axis=0)
    evals, evecs = jnp.linalg.eigh(d.T @ d)
    evecs = evecs[:, ::-1]
    return evecs.at[:, 2].multiply(jnp.where(jnp.linalg.det(evecs) < 0, -1.0, 1.0))


def visible_axes(markers, weights, axes):
    """Principal axes `(3,3)` of the visible markers of one frame (`weights (n,)`, 0 where
    hidden); `axes`, the body's, where every marker is visible.

    The scaled-orthographic hypotheses trust the regression on the two axes of largest
    spread, and the mirror start reflects about the axis of least spread: of the markers the
    frame sees. Four visible beads of a well spread body are a tetrahedron with a plane of
    its own, often far from the body's (the two mirror minima are then those of that plane;
    with the body's axes both starts fell into one minimum and a second one, as low and
    20-40 SDs away, went unseen: a wrong pose labelled `OK`). Only the least-spread
    direction matters (any orthonormal pair spanning the other two gives the same
    hypotheses), so it is found in closed form: the smallest eigenvalue of the scatter by
    the trigonometric solution of the characteristic cubic, its eigenvector as the largest
    cross product of two rows of `C - λ I`. A starting point only: no gradient.
    """
    markers, weights = jax.lax.stop_gradient(markers), jax.lax.stop_gradient(weights)
    _, c = weighted_spread(markers, weights)
    q = (c[0][0] + c[1][1] + c[2][2]) / 3.0
    off = c[0][1] ** 2 + c[0][2] ** 2 + c[1][2] ** 2
    p2 = (c[0][0] - q) ** 2 + (c[1][1] - q) ** 2 + (c[2][2] - q) ** 2 + 2.0 * off
    p = jnp.sqrt(jnp.maximum(p2 / 6.0, 0.0))
    spread = p > 1e-9 * jnp.maximum(jnp.abs(q), 1e-300)
    ps = jnp.where(spread, p, 1.0)
    b = [[(c[i][j] - (q if i == j else 0.0)) / ps for j in range(3)] for i in range(3)]
    det = (b[0][0] * (b[1][1] * b[2][2] - b[1][2] * b[2][1])
           - b[0][1] * (b[1][0] * b[2][2] - b[1][2] * b[2][0])
           + b[0][2] * (b[1][0] * b[2][1] - b[1][1] * b[2][0]))
    phi = jnp.arccos(jnp.clip(0.5 * det, -1.0, 1.0)) / 3.0
    lam = q + 2.0 * p * jnp.cos(phi + 2.0 * jnp.pi / 3.0)
    rows = [jnp.stack([c[i][j] - (lam if i == j else 0.0) for j in range(3)]) for i in range(3)]
    cands = [jnp.cross(rows[0], rows[1]), jnp.cross(rows[0], rows[2]),
             jnp.cross(rows[1], rows[2])]
    norms = [jnp.sum(x**2) for x in cands]
    take1 = norms[1] > norms[0]
    normal, size = jnp.where(take1, cands[1], cands[0]), jnp.maximum(norms[0], norms[1])
    take2 = norms[2] > size
    normal, size = jnp.where(take2, cands[2], normal), jnp.maximum(size, norms[2])
    found = spread & (size > 0.0)
    normal = normal / jnp.sqrt(jnp.where(found, size, 1.0))
    # complete with the body's largest axis made orthogonal (or its second, if parallel)
    first = axes[:, 0] - jnp.dot(axes[:, 0], normal) * normal
    second = axes[:, 1] - jnp.dot(axes[:, 1], normal) * normal
    use2 = jnp.sum(first**2) < 0.25
    first = jnp.where(use2, second, first)
    first = first / jnp.sqrt(jnp.maximum(jnp.sum(first**2), 1e-300))
    frame = jnp.stack([first, jnp.cross(normal, first), normal], axis=1)
    keep = jnp.all(weights > 0) | ~found
    return jnp.where(keep, axes, frame)


def weighted_spread(markers, weights):
    """Weighted centroid (3 scalars) and scatter matrix (3×3 nested lists) of the visible
    markers (sums unrolled over markers, see `_camera.usum`)."""
    wsum = jnp.maximum(usum(weights), 1e-12)
    centroid = [usum(weights * markers[:, k]) / wsum for k in range(3)]
    d = [(markers[:, k] - centroid[k]) for k in range(3)]
    scatter = [[usum(weights * d[a] * d[b]) for b in range(3)] for a in range(3)]
    return centroid, scatter


def is_collinear(scatter, rtol=1e-12):
    """True when a 3×3 scatter matrix (nested lists) has (numerically) rank ≤ 1.

    Uses the invariants `tr C` and `e2 = λ1λ2 + λ1λ3 + λ2λ3 = (tr² - ‖C‖²_F)/2`, which vanish
    together with the second eigenvalue: no eigen-decomposition per frame.
    """
    tr = scatter[0][0] + scatter[1][1] + scatter[2][2]
    frob = sum(scatter[a][b] ** 2 for a in range(3) for b in range(3))
    e2 = 0.5 * (tr**2 - frob)
    return e2 <= rtol * tr**2


def _sym_eig2(a, b, d):
    """Eigenvalues `(lo, hi)` of `[[a, b], [b, d]]` and the unit eigenvector of `lo`."""
    mean = 0.5 * (a + d)
    rad = jnp.sqrt(jnp.maximum((0.5 * (a - d)) ** 2 + b**2, 0.0))
    lo, hi = mean - rad, mean + rad
    v1 = (b, lo - a)
    v2 = (lo - d, b)
    n1, n2 = v1[0] ** 2 + v1[1] ** 2, v2[0] ** 2 + v2[1] ** 2
    vx, vy = jnp.where(n1 >= n2, v1[0], v2[0]), jnp.where(n1 >= n2, v1[1], v2[1])
    nv = vx**2 + vy**2
    ok = nv > 1e-300
    inv = 1.0 / jnp.sqrt(jnp.where(ok, nv, 1.0))
    return lo, hi, jnp.where(ok, vx * inv, 1.0), jnp.where(ok, vy * inv, 0.0)


def sop_hypotheses(markers, pixels, weights, cam: Camera, axes):
    """The two scaled-orthographic poses (world-from-body), stacked on a leading axis of 2."""
    centroid, _ = weighted_spread(markers, weights)
    wsum = jnp.maximum(usum(weights), 1e-12)
    xn = (pixels[:, 0] - cam.pp[0]) / cam.f[0]
    yn = (pixels[:, 1] - cam.pp[1]) / cam.f[1]
    xm, ym = usum(weights * xn) / wsum, usum(weights * yn) / wsum
    d = [markers[:, k] - centroid[k] for k in range(3)]
    e = [axes[0, j] * d[0] + axes[1, j] * d[1] + axes[2, j] * d[2] for j in range(3)]
    gram = [[usum(weights * e[a] * e[b]) for b in range(3)] for a in range(3)]
    ridge = 1e-12 * (gram[0][0] + gram[1][1] + gram[2][2])
    gram = [[gram[a][b] + (ridge if a == b else 0.0) for b in range(3)] for a in range(3)]
    rx = [usum(weights * e[a] * (xn - xm)) for a in range(3)]
    ry = [usum(weights * e[a] * (yn - ym)) for a in range(3)]
    factor = _cholesky_factor(gram)
    cx, cy = _cholesky_substitute(factor, rx), _cholesky_substitute(factor, ry)
    # B = [[cx0, cx1], [cy0, cy1]]; B Bᵀ:
    b00 = cx[0] ** 2 + cx[1] ** 2
    b01 = cx[0] * cy[0] + cx[1] * cy[1]
    b11 = cy[0] ** 2 + cy[1] ** 2
    lo, hi, vx, vy = _sym_eig2(b00, b01, b11)
    scale = jnp.sqrt(jnp.maximum(hi, 1e-30))
    k = jnp.sqrt(jnp.maximum(hi - lo, 0.0))
    depth = 1.0 / scale
    t_cam = jnp.stack([xm * depth, ym * depth, depth])
    world_from_cam = cam.frame.T  # frame is orthogonal

    def one(sign):
        r1 = jnp.stack([cx[0], cx[1], sign * k * vx]) / scale  # rows r1, r2 in the E basis
        r2 = jnp.stack([cy[0], cy[1], sign * k * vy]) / scale
        r1 = r1 / jnp.linalg.norm(r1)
        r2 = r2 - jnp.dot(r1, r2) * r1
        r2 = r2 / jnp.maximum(jnp.linalg.norm(r2), 1e-30)
        r3 = cam.handedness * jnp.cross(r1, r2)
        cam_from_e = jnp.stack([r1, r2, r3])
        world_from_body = world_from_cam @ cam_from_e @ axes.T
        t_world = cam.source + world_from_cam @ t_cam - world_from_body @ jnp.stack(centroid)
        return Pose(_so3.quat_from_matrix(world_from_body), t_world)

    h_plus, h_minus = one(1.0), one(-1.0)
    return Pose(
        jnp.stack([h_plus.quaternion_wxyz, h_minus.quaternion_wxyz]),
        jnp.stack([h_plus.translation_mm, h_minus.translation_mm]),
    )


def mirror_pose(pose: Pose, markers, axes, cam: Camera, weights) -> Pose:
    """The other member of the planar two-fold ambiguity of `pose` (a starting hypothesis).

    A planar layout seen under (weak) perspective projects the same for plane normals `n` and
    its reflection about the line of sight `l` (from the source to the markers' centroid):
    `n' = 2 (n·l) l - n`. The rotation that takes `n` to `n'` with no motion in the image is
    the one about `n × l` by twice the angle between `n` and `l`, applied about the centroid;
    this returns that pose, to be refined by Gauss–Newton like the scaled-orthographic
    hypotheses (for perspective and non-planar layouts the two minima are only near this
    relation). The plane normal is the axis of least spread (`axes[:, 2]`: the visible
    markers', `visible_axes`) and the centroid that of the markers with `weights` (0 where
    hidden). For a well spread 3D body the result is simply a distant pose whose cost is high.

    When the pose is face-on (`n ∥ l`) the mirror coincides with it; NaN-free there.
    """
    r = pose.rotation_matrix()
    cb = jnp.stack(weighted_spread(markers, weights)[0])
    c = r @ cb + pose.translation_mm
    ray = c - cam.source
    ray = ray / jnp.maximum(jnp.linalg.norm(ray), 1e-30)
    normal = r @ axes[:, 2]
    cos = jnp.dot(normal, ray)
    normal = jnp.where(cos < 0, -normal, normal)
    axis = jnp.cross(normal, ray)
    sin2 = jnp.dot(axis, axis)
    small = sin2 < 1e-12
    sin = jnp.sqrt(jnp.where(small, 1.0, sin2))
    angle = jnp.arctan2(sin, jnp.abs(cos))
    # 2θ / sin θ, with its Taylor expansion 2 (1 + sin²/6) near face-on
    factor = jnp.where(small, 2.0 * (1.0 + sin2 / 6.0), 2.0 * angle / sin)
    turn = _so3.quat_from_rotvec(factor * axis)
    q = _so3.quat_multiply(turn, pose.quaternion_wxyz)
    return Pose(q, c - _so3.matrix_from_quat(q) @ cb)
