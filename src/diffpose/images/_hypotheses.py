"""The hypotheses of `find_bodies`: each body's family of bead quadruples and their tables,
the enumeration of blob triples within the magnification range, the fourth-bead screen and
the scaled-orthographic (POSIT) poses, vmapped in JAX over chunks of hypotheses, and the
verification of the survivors by reprojection (see `_find.py`'s module docstring)."""

from __future__ import annotations

import dataclasses
import itertools
from typing import cast

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import numpy.typing as npt

from ..estimate import initial_pose
from ..geometry import Pose, RigidBody, XrayGeometry, project


class _Cam:
    """Pinhole in the detector frame (rows u, v, normal), NumPy."""

    def __init__(self, geometry: XrayGeometry):
        self.frame = np.asarray(geometry.detector_frame(), np.float64)
        self.source = np.asarray(geometry.source_mm, np.float64)
        self.pp = np.asarray(geometry.principal_point_px, np.float64)
        self.f = np.asarray(geometry.focal_length_px(), np.float64)
        self.fm = float(np.mean(self.f))
        self.spacing = np.asarray(geometry.pixel_spacing_mm, np.float64)
        self.sid = float(geometry.sid_mm)
        self.hand = float(np.sign(np.linalg.det(self.frame)))
        rows, cols = geometry.shape
        # steepest ray slope in the field: off-axis perspective slack of the distance bounds
        corners = np.array([[0, 0], [cols - 1, 0], [0, rows - 1], [cols - 1, rows - 1]], float)
        self.max_slope = float(np.max(np.linalg.norm((corners - self.pp) / self.f, axis=1)))

    def rays(self, px):
        """Unit ray directions `(k, 3)` in the detector frame."""
        x = (px - self.pp) / self.f
        d = np.concatenate([x, np.ones((len(px), 1))], axis=1)
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def project(self, points):
        """Ideal pixels `(k, 2)` of world points `(k, 3)` (NaN behind the source)."""
        c = (np.asarray(points, np.float64) - self.source) @ self.frame.T
        z = np.where(c[:, 2:] > 1e-6, c[:, 2:], np.nan)
        return self.pp + self.f * c[:, :2] / z


def _rotations_to_z(d):
    """`(k,3,3)` rotations `Q` with `Q d = e_z` (Rodrigues about `d × e_z`)."""
    k = len(d)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(d, z)
    s = np.linalg.norm(axis, axis=1)
    c = d[:, 2]
    kx = np.zeros((k, 3, 3))
    safe = np.where(s > 1e-12, s, 1.0)
    a = axis / safe[:, None]
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -a[:, 2], a[:, 1], -a[:, 0]
    kx[:, 1, 0], kx[:, 2, 0], kx[:, 2, 1] = a[:, 2], -a[:, 1], a[:, 0]
    eye = np.broadcast_to(np.eye(3), (k, 3, 3))
    q = eye + s[:, None, None] * kx + (1.0 - c)[:, None, None] * (kx @ kx)
    return np.where((s > 1e-12)[:, None, None], q, eye)


# --- bead quadruples -----------------------------------------------------------------------

# triangle shape `2 · area / longest side²` (0.87 equilateral): triangles below _GOOD_SHAPE
# (their scaled-orthographic pose is ill-conditioned) are used only for hidden sets that no
# better triangle survives (a skull's four visible beads may all lie near one line), below
# _MIN_SHAPE (nearly collinear) never
_GOOD_SHAPE = 0.25
_MIN_SHAPE = 0.05


def _quad_family(markers, max_hidden: int, copies: int = 1):
    """Bead quadruples `(i, j, k, l)`: a well-shaped triangle `(i, j, k)` that fixes the
    scaled-orthographic pose and a fourth bead `l` near it (its predicted image is accurate,
    so its search disc is small). Chosen greedily, best first, so that any `max_hidden`
    hidden beads leave `copies` quadruples intact (or as many as exist); the rest are the
    fallback (tried only when the chosen ones give no hypothesis at all)."""
    n = len(markers)
    dist = np.linalg.norm(markers[:, None] - markers[None], axis=2)
    quads, qual = [], []
    for t in itertools.combinations(range(n), 3):
        p = markers[list(t)]
        sides = [dist[t[0], t[1]], dist[t[0], t[2]], dist[t[1], t[2]]]
        area = 0.5 * np.linalg.norm(np.cross(p[1] - p[0], p[2] - p[0]))
        shape = 2 * area / max(sides) ** 2 if max(sides) > 0 else 0.0  # 0.87 equilateral
        if shape < _MIN_SHAPE:
            continue
        for m in range(n):
            if m in t:
                continue
            # anchor (first bead) nearest the fourth: the prediction error grows with it
            i = int(t[int(np.argmin(dist[m, list(t)]))])
            j, k = (x for x in t if x != i)
            quads.append((i, j, k, m))
            # compact quadruples first: their distance bounds admit the fewest blob triples
            span = max(max(sides), float(np.max(dist[m, list(t)])))
            # well-shaped triangles first; thin ones only where a hidden set needs them
            qual.append((shape >= _GOOD_SHAPE, -span / (0.5 + shape)))
    order = [quads[i] for i in sorted(range(len(quads)), key=lambda q: qual[q], reverse=True)]
    hidden = [set(h) for r in range(max_hidden + 1) for h in itertools.combinations(range(n), r)]
    chosen, rest, sets = [], [], []
    for q in order:
        s = set(q)
        # two quadruples of the same beads count twice: their triangles differ, and a
        # triangle seen face-on can fail (its two mirror poses coincide) where another holds
        need = any(sum(1 for c in sets if not (c & h)) < copies and not (s & h) for h in hidden)
        if need:
            chosen.append(q)
            sets.append(s)
        else:
            rest.append(q)
    return chosen, rest


@dataclasses.dataclass
class _BodyModel:
    name: str
    body: RigidBody
    markers: np.ndarray
    dist: np.ndarray
    quads: list
    fallback: list


_FAMILIES: dict = {}


def _body_model(name, body, max_hidden):
    m = np.asarray(body.markers_mm, np.float64)
    n = len(m)
    key = (m.tobytes(), n, min(int(max_hidden), n - 4))
    if key not in _FAMILIES:
        if len(_FAMILIES) > 256:
            _FAMILIES.clear()
        _FAMILIES[key] = _quad_family(m, key[2], copies=2)
    chosen, rest = _FAMILIES[key]
    return _BodyModel(name, body, m, np.linalg.norm(m[:, None] - m[None], axis=2), chosen, rest)


def _quad_tables(model: _BodyModel, quads):
    """Per quadruple: bead coordinates in its triangle frame `(Q,n,3)` (anchor at the origin),
    the inverse of the triangle's 2×2 plane matrix `(Q,2,2)`, and the bead indices `(Q,4)`."""
    mk = model.markers
    local, minv = [], []
    for i, j, k, _ in quads:
        e1 = mk[j] - mk[i]
        e1 = e1 / np.linalg.norm(e1)
        w = mk[k] - mk[i]
        e2 = w - np.dot(w, e1) * e1
        e2 /= np.linalg.norm(e2)
        loc = (mk - mk[i]) @ np.stack([e1, e2, np.cross(e1, e2)]).T
        local.append(loc)
        minv.append(np.linalg.inv(np.array([[loc[j, 0], loc[k, 0]], [loc[j, 1], loc[k, 1]]])))
    return np.array(local), np.array(minv), np.array(quads, np.int64)


def _enumerate(model: _BodyModel, quad, dist_px, bound_scale, tol_px):
    """Ordered blob triples `(a, b, c)` for the quadruple's triangle whose pairwise image
    distances are within `bound_scale · D + tol` (D the beads' 3D distances)."""
    i, j, k, _ = quad
    m = dist_px.shape[0]
    eye = np.eye(m, dtype=bool)
    bound = lambda p, q: bound_scale * model.dist[p, q] + tol_px  # noqa: E731
    ab = (dist_px <= bound(i, j)) & ~eye
    ac = (dist_px <= bound(i, k)) & ~eye
    bc = (dist_px <= bound(j, k)) & ~eye
    pa, pb = np.nonzero(ab)
    q, c = np.nonzero(ac[pa] & bc[pb])
    return pa[q], pb[q], c


def _posit(virt, a, b, c, local, quad, minv, sign, f, hand, iters=3):
    """Perspective pose of a blob triple by POSIT iterations (DeMenthon & Davis) on the
    scaled-orthographic solution of `_sop`, for one mirror `sign`: the triangle's image points
    are corrected by their estimated relative depths `1 + ε = Z / Z_anchor` and the pose
    re-solved. Returns a function predicting the images `(T,k,2)` of beads `(T,k,3)` (triangle
    frame) in the anchor's virtual image, and the scale `s (T,)` px/mm."""
    rows = jnp.arange(a.shape[0])
    lb, lc = local[rows, quad[:, 1]], local[rows, quad[:, 2]]
    qb, qc = virt[a, b], virt[a, c]
    eb = ec = jnp.zeros(a.shape[0])

    def solve(eb, ec):
        lmat, cvec, scale = _sop_map(qb * (1 + eb)[:, None], qc * (1 + ec)[:, None], minv)
        cvec = sign[:, None] * cvec
        safe = jnp.where(scale > 0, scale, 1.0)
        r1 = jnp.concatenate([lmat[:, 0], cvec[:, :1]], 1) / safe[:, None]
        r2 = jnp.concatenate([lmat[:, 1], cvec[:, 1:]], 1) / safe[:, None]
        r3 = hand * jnp.cross(r1, r2)
        return lmat, cvec, scale, r3

    for _ in range(iters):
        lmat, cvec, scale, r3 = solve(eb, ec)
        eb = scale * jnp.sum(r3 * lb, -1) / f
        ec = scale * jnp.sum(r3 * lc, -1) / f
    lmat, cvec, scale, r3 = solve(eb, ec)

    def predict(pts):
        # written out: XLA's CPU batched matmul of 2 x 2 blocks costs ~10x the arithmetic
        sop = jnp.sum(lmat[:, None, :, :] * pts[:, :, None, :2], -1) \
            + cvec[:, None, :] * pts[..., 2:3]
        eps = scale[:, None] * jnp.sum(r3[:, None, :] * pts, -1) / f
        return sop / jnp.maximum(1.0 + eps, 1e-3)[..., None]

    return predict, scale


def _sop_map(qb, qc, minv):
    """`_sop` from the two image vectors (anchor at the origin)."""
    lmat = qb[:, :, None] * minv[:, None, 0, :] + qc[:, :, None] * minv[:, None, 1, :]
    g00 = jnp.sum(lmat[:, 0] ** 2, -1)
    g01 = jnp.sum(lmat[:, 0] * lmat[:, 1], -1)
    g11 = jnp.sum(lmat[:, 1] ** 2, -1)
    mean = 0.5 * (g00 + g11)
    rad = jnp.sqrt(jnp.maximum((0.5 * (g00 - g11)) ** 2 + g01 ** 2, 0.0))
    lo, hi = mean - rad, mean + rad
    v1 = jnp.stack([g01, lo - g00], 1)
    v2 = jnp.stack([lo - g11, g01], 1)
    v = jnp.where((jnp.sum(v1 ** 2, 1) >= jnp.sum(v2 ** 2, 1))[:, None], v1, v2)
    nv = jnp.sqrt(jnp.sum(v ** 2, 1))
    v = jnp.where((nv > 1e-300)[:, None], v / jnp.where(nv > 0, nv, 1.0)[:, None],
                  jnp.array([1.0, 0.0]))
    return lmat, jnp.sqrt(jnp.maximum(hi - lo, 0.0))[:, None] * v, jnp.sqrt(jnp.maximum(hi, 0.0))


def _owner_map(ideal, ok, shape, step=64):
    """Nearest-blob map of the ideal image: `(owner (H,W) int32, origin (2,))`, `owner[v, u]`
    the index of the blob nearest to pixel `(u, v) + origin` (−1 without blobs). It covers
    the image and every blob with a margin of `step` px, its bounds rounded to multiples of
    `step` (few shapes, few compilations). OpenCV's labelled distance transform uses a 5×5
    chamfer mask: exact near the blobs (the few px of the fourth-bead tolerance), the label
    ~1 % wrong tens of px away, where the exact distance test rejects it anyway."""
    rows, cols = shape
    good = np.flatnonzero(ok)
    pts = np.rint(ideal[good]).astype(np.int64).reshape(-1, 2)
    lo = np.minimum(pts.min(axis=0, initial=0), 0) - step
    hi = np.maximum(pts.max(axis=0, initial=0) + 1, (cols, rows)) + step
    lo = (lo // step) * step
    size = -(-(hi - lo) // step) * step
    if not good.size:
        return np.full((int(size[1]), int(size[0])), -1, np.int32), lo.astype(np.float64)
    site = np.ones((int(size[1]), int(size[0])), np.uint8)
    uu, vv = pts[:, 0] - lo[0], pts[:, 1] - lo[1]
    site[vv, uu] = 0
    _, lab = cv2.distanceTransformWithLabels(site, cv2.DIST_L2, cv2.DIST_MASK_PRECISE,
                                             labelType=cv2.DIST_LABEL_PIXEL)
    lab = cast("npt.NDArray[np.int32]", lab)  # CV_32S labels
    lut = np.full(int(lab.max()) + 1, -1, np.int32)
    lut[lab[vv, uu]] = good
    return lut[lab], lo.astype(np.float64)


@jax.jit
def _fourth_bead(virt, virt_ok, a, b, c, qid, local_t, minv_t, quad_t, reach_t, s_lo, s_hi,
                 tol_px, f, hand, rot, ideal, pp, f2, owner, origin):
    """For each blob triple (padded batch `T`): is its scale in range, and for which mirror
    does the quadruple's fourth bead land on a blob (and on which)? `(in_range (T,),
    hit (T,2), blob (T,2))`.

    The fourth bead's prediction is taken back from anchor `a`'s virtual image to the ideal
    image (`rot (M,3,3)` the anchors' rotations, `pp`, `f2` the pinhole), where the nearest
    blob is looked up in the frame's nearest-blob map (`_owner_map`: `owner`, `origin`) and
    its distance to `ideal (M,2)` tested: O(T) instead of a `(T,M)` distance table (the
    kernel's largest cost). The image distances differ from the virtual ones by < 2 % (the
    field's steepest ray). In float32: a screening test at tolerances of ~0.5 px, where
    float32's 1e-4 px rounding is immaterial (the survivors are re-posed in float64)."""
    f32 = jnp.float32
    virt, local_t, minv_t, reach_t, rot, ideal, pp, f2, origin = (
        x.astype(f32) for x in (virt, local_t, minv_t, reach_t, rot, ideal, pp, f2, origin))
    f, hand, tol_px, s_lo, s_hi = (jnp.asarray(x, f32) for x in (f, hand, tol_px, s_lo, s_hi))
    local, minv, quad = local_t[qid], minv_t[qid], quad_t[qid]
    rows = jnp.arange(a.shape[0])
    l4 = local[rows, quad[:, 3]][:, None, :]  # (T,1,3)
    qa = rot[a]  # (T,3,3): detector frame -> anchor's virtual camera
    hgt, wid = owner.shape
    hits, blobs, scales = [], [], []
    for sg in (1.0, -1.0):
        predict, scale = _posit(virt, a, b, c, local, quad, minv, jnp.full(a.shape, sg), f,
                                hand)
        p4 = predict(l4)[:, 0]  # (T,2), virtual image of anchor a
        ray = qa[:, 0, :] * p4[:, :1] + qa[:, 1, :] * p4[:, 1:] + qa[:, 2, :] * f  # Q_aᵀ (x, y, f)
        safe = jnp.where(ray[:, 2:] > 0, ray[:, 2:], 1.0)
        px = jnp.where(ray[:, 2:] > 0, pp + f2 * ray[:, :2] / safe, -1e6)
        cell = jnp.round(px - origin).astype(jnp.int32)
        inside = (cell[:, 0] >= 0) & (cell[:, 0] < wid) & (cell[:, 1] >= 0) & (cell[:, 1] < hgt)
        cand = jnp.where(inside, owner[jnp.clip(cell[:, 1], 0, hgt - 1),
                                       jnp.clip(cell[:, 0], 0, wid - 1)], -1)
        near = jnp.maximum(cand, 0)
        usable = (cand >= 0) & virt_ok[near] & (cand != a) & (cand != b) & (cand != c)
        d2 = jnp.where(usable, jnp.sum((ideal[near] - px) ** 2, -1), jnp.inf)
        # residual perspective error after POSIT and noise amplified by the lever arm
        tol = tol_px * (1.0 + reach_t[qid] / 40.0) + 2e-3 * scale * reach_t[qid]
        hits.append(d2 <= tol ** 2)
        blobs.append(near)
        scales.append(scale)
    scale = jnp.maximum(scales[0], scales[1])
    in_range = (scale >= s_lo) & (scale <= s_hi)
    return in_range, jnp.stack(hits, 1) & in_range[:, None], jnp.stack(blobs, 1)


@jax.jit
def _sop_assign(virt, virt_ok, a, b, c, sign, qid, local_t, minv_t, quad_t, anchor_dist_t,
                tol_px, f, hand):
    """How many beads' predicted images (for the surviving (triple, mirror) pairs) land on a
    blob within tolerance: `(S,)`, to rank the hypotheses."""
    local, minv, quad = local_t[qid], minv_t[qid], quad_t[qid]
    predict, scale = _posit(virt, a, b, c, local, quad, minv, sign, f, hand)
    pred = predict(local)  # (S,n,2)
    va = virt[a]
    d2 = jnp.sum((va[:, None] - pred[:, :, None]) ** 2, -1)  # (S,n,M)
    d2 = jnp.where(virt_ok[None, None], d2, jnp.inf)
    dmin = jnp.min(d2, -1)
    tol = tol_px * (1.0 + anchor_dist_t[qid] / 40.0) + 4e-3 * scale[:, None] * anchor_dist_t[qid]
    return jnp.sum(dmin <= tol ** 2, axis=-1)


_CHUNK_T = 16384
_CHUNK_S = 1024


def _pad(x, size, value=0):
    out = np.full((size,) + x.shape[1:], value, dtype=x.dtype)
    out[:len(x)] = x
    return out


def _body_hypotheses(model: _BodyModel, quads, virt, virt_ok, dist_px, s_lo, s_hi, slack,
                     tol_px, f, hand, image):
    """Correspondences `(h, n)` (blob per bead, −1 = none, ≥ 4 beads each) from a family of
    bead quadruples, and how many blob triples had a scale in the magnification range."""
    n = len(model.markers)
    local_t, minv_t, quad_t = _quad_tables(model, quads)
    reach_t = model.dist[quad_t[:, 0], quad_t[:, 3]]
    anchor_dist_t = model.dist[quad_t[:, 0]]  # (Q,n)
    parts = [_enumerate(model, q, dist_px, s_hi * slack, tol_px) for q in quads]
    qid = np.concatenate([np.full(len(p[0]), k) for k, p in enumerate(parts)]).astype(np.int64)
    a, b, c = (np.concatenate([p[r] for p in parts]).astype(np.int64) for r in range(3))
    if not len(a):
        return np.zeros((0, n), np.int64), np.zeros(0, np.int64), 0
    qpad = _bucket(len(quads), 16)
    local_t, minv_t, quad_t, reach_t, anchor_dist_t = (
        _pad(x, qpad) for x in (local_t, minv_t, quad_t, reach_t, anchor_dist_t))
    tables = (jnp.asarray(local_t), jnp.asarray(minv_t), jnp.asarray(quad_t))
    # fixed chunk sizes: one executable per (blob count bucket, body size), whatever the
    # number of candidates
    in_range, hit, fourth = [], [], []
    for s in range(0, len(a), _CHUNK_T):
        args = [jnp.asarray(_pad(x[s:s + _CHUNK_T], _CHUNK_T)) for x in (a, b, c, qid)]
        r, h, d = _fourth_bead(virt, virt_ok, *args, *tables, jnp.asarray(reach_t),
                               s_lo / slack, s_hi * slack, tol_px, f, hand, *image)
        in_range.append(np.asarray(r))
        hit.append(np.asarray(h))
        fourth.append(np.asarray(d))
    in_range, hit = np.concatenate(in_range)[:len(a)], np.concatenate(hit)[:len(a)]
    fourth = np.concatenate(fourth)[:len(a)]
    t_idx, sgn = np.nonzero(hit)
    none = np.zeros((0, n), np.int64), np.zeros(0, np.int64), int(np.count_nonzero(in_range))
    if not len(t_idx):
        return none
    sign = np.where(sgn == 0, 1.0, -1.0)
    a, b, c, qid, d = a[t_idx], b[t_idx], c[t_idx], qid[t_idx], fourth[t_idx, sgn]
    count = []
    for s in range(0, len(a), _CHUNK_S):
        sargs = [jnp.asarray(_pad(x[s:s + _CHUNK_S], _CHUNK_S)) for x in (a, b, c, sign, qid)]
        count.append(np.asarray(_sop_assign(virt, virt_ok, *sargs, *tables,
                                            jnp.asarray(anchor_dist_t), tol_px, f, hand)))
    count = np.concatenate(count)[:len(a)]
    quads_a = np.asarray(quads, np.int64)[qid]  # (S,4) bead indices
    assign = np.full((len(a), n), -1, np.int64)
    rows = np.arange(len(a))
    for col, blob in enumerate((a, b, c, d)):
        assign[rows, quads_a[:, col]] = blob
    return assign, count, int(np.count_nonzero(in_range))


# --- verification in JAX -------------------------------------------------------------------

def _bucket(k: int, lo: int = 64, step: int = 4) -> int:
    """Padded batch size: `lo · step^e ≥ k` (few sizes, so few compilations)."""
    size = lo
    while size < k:
        size *= step
    return size


@jax.jit
def _verify(markers, quat, trans, blobs, blob_ok, geometry, gate, sigma, gain):
    """Project every bead of every hypothesis, match to the nearest blob within `gate`
    (a blob to the nearer of two beads), score. Shapes: quat (H,4), blobs (M,2)."""
    pose = Pose(quat, trans)
    px = project(geometry, pose.apply(markers))  # (H,n,2)
    d2 = jnp.sum((px[:, :, None, :] - blobs[None, None]) ** 2, axis=-1)  # (H,n,M)
    d2 = jnp.where(blob_ok[None, None], d2, jnp.inf)
    d2 = jnp.where(jnp.isfinite(d2), d2, jnp.inf)
    idx = jnp.argmin(d2, axis=-1)
    best = jnp.min(d2, axis=-1)
    hit = best <= gate ** 2
    n = markers.shape[0]
    same = (idx[:, :, None] == idx[:, None, :]) & hit[:, :, None] & hit[:, None, :]
    tie = jnp.arange(n)[None, :, None] > jnp.arange(n)[None, None, :]
    beaten = same & ((best[:, None, :] < best[:, :, None])
                     | ((best[:, None, :] == best[:, :, None]) & tie))
    hit = hit & ~jnp.any(beaten, axis=-1)
    score = jnp.sum(jnp.where(hit, gain - best / (2.0 * sigma ** 2), 0.0), axis=-1)
    return jnp.where(hit, idx, -1), jnp.where(hit, jnp.sqrt(best), jnp.nan), score


def _poses(body, blobs, assign, geometry, gn_steps):
    px = np.where((assign >= 0)[..., None], blobs[np.maximum(assign, 0)], np.nan)
    pose = initial_pose(body, px, geometry, gn_steps=gn_steps)
    return np.asarray(pose.quaternion_wxyz), np.asarray(pose.translation_mm)
