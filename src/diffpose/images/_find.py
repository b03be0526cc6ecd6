"""`find_bodies`: which blob is which bead of which body, from full-frame detection alone.

No clicks: the start of tracking (and a recovery after loss) without a user marking beads.
Hypothesise and verify (RANSAC-style, but exhaustive over a small family of bead triples):

1. **Detection.** Every bead-like blob of the frame (`diffpose.detect_blobs`), undistorted to
   the ideal pinhole image when a distortion model is given.
2. **Hypotheses from bead quadruples, pruned by invariants.** For each body, a family of
   compact bead quadruples `(i, j, k | l)` is chosen so that any `max_hidden` hidden beads
   leave one intact. For the triangle `(i, j, k)` every ordered blob triple `(a, b, c)` is a
   candidate whose pairwise image distances are bounded by the body's 3D distances times the
   largest image scale the magnification range allows (`|x_a - x_b| ≤ s_max D_ij`, `s = f / z`
   px/mm). The images are rotated to a virtual camera looking along blob `a`'s ray; there the
   triangle's scaled-orthographic pose (the two mirror solutions of `L Lᵀ + c cᵀ = s² I`, the
   equations of `diffpose.initial_pose`) is refined to a perspective pose by POSIT iterations
   (DeMenthon & Davis); its scale must lie in the magnification range and the fourth bead `l`
   must land on a blob. The survivors are candidate 4-tuples (all in jit-compiled, vmapped
   calls of fixed chunk size).
3. **Poses and verification in JAX.** The 4-tuples (padded to a fixed batch size, so one
   executable per shape) get perspective poses from the library's own initialisation
   (`diffpose.initial_pose`, vmapped over hypotheses), every bead is projected and matched
   to its nearest blob; the best 64 are re-posed on all their inliers and matched again
   (twice). A hypothesis scores the log-likelihood ratio of "these blobs are the
   body's beads" against "they are clutter": each matched bead adds
   `log(p / (2π σ² λ)) − r² / (2σ²)` (`σ` the calibrated centroid noise, `λ` the blob
   density of the frame, `p / (1 − p)` the odds of a bead being visible), so a bead is an
   inlier when it adds evidence.
4. **Assignment across bodies.** The body whose best hypothesis has the largest margin over
   its runner-up is decided first; its blobs are taken out of every other body's hypotheses
   and their margins recomputed before the next is decided (a blob goes to one body).
5. **Confidence.** `margin` is the score of the best hypothesis minus that of the best
   *conflicting* one (another blob for some bead, or the "not in the image" null score 0): a
   log-likelihood ratio; `confidence = 1 / (1 + e^{-margin})`. A body whose runner-up is
   within `min_margin` (near-symmetric bead layouts, a mirror pose that fits as well) is
   reported `AMBIGUOUS` with no pixels rather than guessed.
6. **Refinement.** `solve_pose` on all inliers at the calibrated noise; its χ² test and
   mirror check must pass too (a failed χ² test drops the worst bead and solves again, up
   to twice, while 5 beads remain).

Conventions: pixels `(u, v)` = (column, row), the centre of the top-left pixel is `(0, 0)`;
mm; poses world-from-body.
"""

from __future__ import annotations

import dataclasses
import enum
import itertools
import math
from collections.abc import Mapping, Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from ..estimate import PoseFit, Status, initial_pose, solve_pose
from ..geometry import Pose, RigidBody, XrayGeometry, pixel_distortion, project
from ._detect import DetectionParams, detect_blobs

__all__ = ["BodyMatch", "MatchStatus", "find_bodies"]


class MatchStatus(enum.IntEnum):
    """Outcome of `find_bodies` for one body (0 = found)."""

    FOUND = 0
    AMBIGUOUS = 1
    LOW_CONFIDENCE = 2
    NOT_FOUND = 3
    OUT_OF_RANGE = 4
    TOO_FEW_BLOBS = 5
    NO_BLOBS = 6


@dataclasses.dataclass(frozen=True)
class BodyMatch:
    """One body found (or not) in one image by `find_bodies`.

    Attributes:
        name: the body's name.
        pose: world-from-body `Pose` (NaN when not `FOUND`).
        pixels: `(n, 2)` the blob `(u, v)` of each bead in the body's marker order, in the
            image as given (distorted, when a distortion model is used); NaN = not seen. All
            NaN unless the status is `FOUND`.
        blob_index: `(n,)` index of each bead's blob in `blobs_px` (−1: not seen).
        num_inliers: beads matched to a blob.
        rms_px: RMS reprojection error of the refined pose on its inliers, pixels.
        margin: log-likelihood ratio of the best hypothesis over the best conflicting one
            (or over "not in the image"); `inf` is never reported.
        confidence: `1 / (1 + exp(-margin))`, the probability of the reported labelling
            against its runner-up under the inlier/clutter model.
        ambiguous: the runner-up was within `min_margin` (or the pose has a mirror
            solution that fits as well).
        status: `MatchStatus` code; `message` says what was (not) found.
        fit: the refined `PoseFit` (covariance at the calibrated noise), or None.
        blobs_px: `(k, 2)` every blob detected in the frame (shared by all bodies).
    """

    name: str
    pose: Pose
    pixels: np.ndarray
    blob_index: np.ndarray
    num_inliers: int
    rms_px: float
    margin: float
    confidence: float
    ambiguous: bool
    status: MatchStatus
    message: str
    fit: PoseFit | None = None
    blobs_px: np.ndarray | None = None

    @property
    def found(self) -> bool:
        return self.status == MatchStatus.FOUND


# --- input checks --------------------------------------------------------------------------

def _as_bodies(bodies) -> list[tuple[str, RigidBody]]:
    """Named bodies from a RigidBody, a list of them, a dict name → RigidBody or (n,3) array
    (an unordered bead list, e.g. an XMALab reference file)."""
    if isinstance(bodies, RigidBody):
        bodies = [bodies]
    if isinstance(bodies, Mapping):
        items = list(bodies.items())
    elif isinstance(bodies, Sequence) and not isinstance(bodies, (str, bytes)):
        items = [(getattr(b, "name", ""), b) for b in bodies]
    else:
        raise TypeError(f"find_bodies: bodies must be a RigidBody, a list of them or a dict "
                        f"name -> RigidBody / (n, 3) bead list; got {type(bodies).__name__}.")
    if not items:
        raise ValueError("find_bodies: no bodies given.")
    out, seen = [], set()
    for k, (name, b) in enumerate(items):
        if not isinstance(b, RigidBody):
            arr = np.asarray(b)
            if arr.ndim != 2 or arr.shape[1] != 3 or not np.issubdtype(arr.dtype, np.number):
                raise TypeError(f"find_bodies: body {name or k!r} must be a RigidBody or an "
                                f"(n, 3) array of bead centres in mm; got "
                                f"{type(b).__name__} {np.shape(b)}.")
            b = RigidBody(arr.astype(np.float64), 0.5, name=str(name))
        name = str(name) if name else b.name
        if not name:
            raise ValueError("find_bodies: every body needs a name (RigidBody(..., name=...) or "
                             "a dict {name: body}).")
        if name in seen:
            raise ValueError(f"find_bodies: two bodies are named {name!r}.")
        seen.add(name)
        out.append((name, b))
    return out


def _range(value, name, lo=0.0):
    try:
        a, b = (float(x) for x in value)
    except (TypeError, ValueError):
        raise TypeError(f"find_bodies: {name} must be a pair (low, high); got {value!r}.") \
            from None
    if not (math.isfinite(a) and math.isfinite(b) and lo < a <= b):
        raise ValueError(f"find_bodies: {name} must be finite with {lo} < low ≤ high; got "
                         f"{value!r}.")
    return a, b


def _positive(value, name):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"find_bodies: {name} must be a positive number; got {value!r}.") \
            from None
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"find_bodies: {name} must be positive and finite; got {value!r}.")
    return v


# --- the camera, host side -----------------------------------------------------------------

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


def _radius_groups(radii, ratio=1.3):
    """Detection radii for beads of these projected radii: one per group of sizes within
    `ratio` of the group's smallest (the median of each group), smallest first."""
    r = np.sort(np.asarray(radii, np.float64)[np.isfinite(radii) & (radii > 0)])
    if not r.size:
        raise ValueError("find_bodies: the bodies' bead radii must be positive.")
    groups, start = [], 0
    for q in range(1, r.size + 1):
        if q == r.size or r[q] > ratio * r[start]:
            groups.append(float(np.median(r[start:q])))
            start = q
    return groups


def _detect_at_radii(img, radii, **kw):
    """`detect_blobs` at each radius, merged. Bodies with beads of different sizes (a stylus'
    1.6 mm balls and 1 mm tantalum beads) are each detected at their own scale: a bead much
    larger than `radius_px` has its centroid biased by the refinement's background ring
    lying on the bead. A blob of a smaller scale within the larger radius of a larger-scale
    blob is the same bead and dropped, unless two or more of them fall there (two small beads
    that the larger scale merged: then the merged blob is dropped instead)."""
    kept = detect_blobs(img, radii[-1], **kw)
    for r in reversed(radii[:-1]):
        small = detect_blobs(img, r, **kw)
        if not len(kept) or not len(small):
            kept = kept if len(kept) else small
            continue
        near = np.linalg.norm(small[:, None] - kept[None], axis=2) < radii[-1]
        merged = np.count_nonzero(near, axis=0) >= 2
        keep_small = ~np.any(near[:, ~merged], axis=1)
        kept = np.concatenate([kept[~merged], small[keep_small]])
    return kept[:kw["max_blobs"]] if "max_blobs" in kw else kept


def _conflicts(best, others):
    """Rows of `others` (H,n) whose labelling contradicts `best` (n,)."""
    both = (best[None] >= 0) & (others >= 0)
    c1 = np.any(both & (others != best[None]), axis=1)
    used = best[best >= 0]
    bead_of = {int(x): int(i) for i, x in enumerate(best) if x >= 0}
    c2 = np.zeros(len(others), bool)
    if used.size:
        inside = np.isin(others, used) & (others >= 0)
        owner = np.vectorize(lambda x: bead_of.get(int(x), -2))(np.where(inside, others, -1))
        c2 = np.any(inside & (owner != np.arange(others.shape[1])[None]), axis=1)
    return c1 | c2


def _nan_pose():
    return Pose(jnp.full(4, jnp.nan, jnp.float64), jnp.full(3, jnp.nan, jnp.float64))


def find_bodies(image, bodies, geometry: XrayGeometry, *, distortion=None,
                detection: DetectionParams | None = None, radius_px=None,
                magnification=(1.1, 2.0), sigma_px: float = 0.3, max_hidden: int = 2,
                min_margin: float = 9.0, visible_odds: float = 9.0, blobs_px=None,
                min_contrast: float = 6.0, max_blobs: int = 200, mask=None,
                max_hypotheses: int = 1024) -> list[BodyMatch]:
    """Identify the beads of every body in one radiograph, with no user input.

    Arguments:
        image: `(H, W)` greyscale radiograph (NumPy, JAX or read-only arrays; any real dtype).
        bodies: a `RigidBody`, a list of named ones, or a dict `name → RigidBody` or
            `name → (n, 3)` bead centres in mm (an unordered bead list such as an XMALab
            reference file: the result's `pixels` follow the given order).
        geometry: the calibrated `XrayGeometry` (ideal pinhole; see `distortion`).
        distortion: optional model with `distort(px)` / `undistort(px)` on `(k, 2)` pixels
            (e.g. `diffpose.IntensifierDistortion`), or a `BrownConrady`, adapted with
            `geometry`'s camera matrix (`pixel_distortion`): detection in the image as given,
            matching and poses on undistorted centroids.
        detection: `DetectionParams` for `detect_blobs` (polarity, LoG kernel, criteria).
        radius_px: projected bead radius for detection, pixels; default from the beads' mm
            radii at the geometric mean of the magnification range (one detection pass per
            group of bead sizes within 30 %, merged).
        magnification: `(low, high)` range of the body's geometric magnification
            `SID / source-to-body distance` (≥ 1 between source and detector); it bounds the
            image scale `s = M / pixel_spacing` (px per mm) of every hypothesis.
        sigma_px: the calibrated centroid noise (pixels, detection plus model error) of the
            likelihood; a bead within about `σ √(2 · gain)` (≈ 2 px at 0.3) is an inlier.
        max_hidden: the triple family keeps two intact triples for up to this many hidden
            beads per body; more hidden beads (≥ 4 must stay visible) are still handled by
            the fallback triples, at more cost.
        min_margin: log-likelihood ratio to the runner-up below which a body is `AMBIGUOUS`
            (9 ≈ odds of 8000 : 1).
        visible_odds: prior odds of a bead being visible (in the score's per-bead gain).
        blobs_px: optional `(k, 2)` blob centroids to use instead of detecting them.
        min_contrast, max_blobs, mask: passed to `detect_blobs`.
        max_hypotheses: per body, at most this many verified hypotheses (the ones with the
            most scaled-orthographic inliers are kept).

    Returns:
        One `BodyMatch` per body, in the order given. Never raises for data problems (no
        blobs, too few, a body hidden or out of the magnification range): each body gets a
        status and a message. Raises `ValueError` / `TypeError` for wrong arguments.
    """
    items = _as_bodies(bodies)
    if not isinstance(geometry, XrayGeometry):
        raise TypeError(f"find_bodies: geometry must be an XrayGeometry; got "
                        f"{type(geometry).__name__}.")
    if image is None or not hasattr(np.asarray(image), "ndim"):
        raise TypeError("find_bodies: image must be an array.")
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"find_bodies: image must be a 2D (H, W) array; got shape {img.shape}.")
    if not (np.issubdtype(img.dtype, np.integer) or np.issubdtype(img.dtype, np.floating)) \
            or img.dtype == np.bool_:
        raise TypeError(f"find_bodies: image must hold real numbers; got dtype {img.dtype}.")
    if tuple(img.shape) != tuple(geometry.shape):
        raise ValueError(f"find_bodies: image shape {img.shape} differs from the geometry's "
                         f"{tuple(geometry.shape)}.")
    try:
        distortion = pixel_distortion(distortion, geometry)
    except TypeError as err:
        raise TypeError(f"find_bodies: {err}") from None
    if detection is not None and not isinstance(detection, DetectionParams):
        raise TypeError("find_bodies: detection must be a DetectionParams.")
    m_lo, m_hi = _range(magnification, "magnification")
    sigma = _positive(sigma_px, "sigma_px")
    min_margin = _positive(min_margin, "min_margin")
    odds = _positive(visible_odds, "visible_odds")
    if isinstance(max_hidden, bool) or int(max_hidden) != max_hidden or max_hidden < 0:
        raise ValueError(f"find_bodies: max_hidden must be a non-negative integer; got "
                         f"{max_hidden!r}.")
    if isinstance(max_hypotheses, bool) or int(max_hypotheses) != max_hypotheses \
            or max_hypotheses < 64:
        raise ValueError(f"find_bodies: max_hypotheses must be an integer ≥ 64; got "
                         f"{max_hypotheses!r}.")
    cam = _Cam(geometry)
    if radius_px is None:
        r_mm = np.concatenate([np.atleast_1d(np.asarray(b.radius_mm, np.float64))
                               for _, b in items])
        radii = _radius_groups(r_mm * math.sqrt(m_lo * m_hi) / float(np.mean(cam.spacing)))
    else:
        radii = [_positive(radius_px, "radius_px")]

    # 1. blobs
    if blobs_px is None:
        blobs = _detect_at_radii(img, radii, params=detection, min_contrast=min_contrast,
                                 max_blobs=max_blobs, mask=mask)
    else:
        blobs = np.array(blobs_px, dtype=np.float64)
        if blobs.ndim != 2 or blobs.shape[1] != 2:
            raise ValueError(f"find_bodies: blobs_px must have shape (k, 2); got {blobs.shape}.")
        blobs = blobs[np.all(np.isfinite(blobs), axis=1)]
    blobs = np.asarray(blobs, np.float64).reshape(-1, 2)
    ideal = blobs if distortion is None or not len(blobs) else np.asarray(
        distortion.undistort(blobs), np.float64)
    ok_blob = np.all(np.isfinite(ideal), axis=1)
    num = len(blobs)

    def empty(name, body, status, message):
        n = body.markers_mm.shape[0]
        return BodyMatch(name, _nan_pose(), np.full((n, 2), np.nan), np.full(n, -1), 0,
                         math.nan, 0.0, 0.0, False, status, message, None, blobs)

    if num == 0:
        return [empty(nm, b, MatchStatus.NO_BLOBS, f"{nm}: no blobs detected in the image "
                      f"(check polarity {(detection or DetectionParams()).polarity!r}, "
                      f"radius_px {', '.join(f'{r:.3g}' for r in radii)} and "
                      f"min_contrast)") for nm, b in items]

    # 2. hypotheses per body
    s_lo, s_hi = m_lo / float(np.max(cam.spacing)), m_hi / float(np.min(cam.spacing))
    area = float(img.shape[0] * img.shape[1])
    density = max(num, 4) / area
    gain = math.log(odds / (2.0 * math.pi * sigma ** 2 * density))
    if gain <= 0:
        gain = 1.0
    gate = sigma * math.sqrt(2.0 * gain)
    rays = cam.rays(np.where(ok_blob[:, None], ideal, cam.pp))
    rot = _rotations_to_z(rays)  # (m,3,3): Q_a
    w = np.einsum("aij,xj->axi", rot, rays)
    virt = cam.fm * w[..., :2] / w[..., 2:3]  # (m,m,2) blob x in anchor a's virtual image
    dist_px = np.linalg.norm(ideal[:, None] - ideal[None], axis=2)
    dist_px = np.where(ok_blob[:, None] & ok_blob[None], dist_px, np.inf)
    mpad = _bucket(num, 64, 2)
    virt_pad = np.full((mpad, mpad, 2), 1e9)
    virt_pad[:num, :num] = virt
    virt_j = jnp.asarray(virt_pad)
    virt_ok = jnp.asarray(np.arange(mpad) < num) & jnp.asarray(_pad(ok_blob, mpad, False))
    blobs_pad = np.full((mpad, 2), 1e9)
    blobs_pad[:num] = np.where(ok_blob[:, None], ideal, 1e9)
    blob_ok = np.zeros(mpad, bool)
    blob_ok[:num] = ok_blob
    rot_pad = np.broadcast_to(np.eye(3), (mpad, 3, 3)).copy()
    rot_pad[:num] = rot
    owner, origin = _owner_map(ideal, ok_blob, img.shape)
    image = (jnp.asarray(rot_pad), jnp.asarray(blobs_pad), jnp.asarray(cam.pp),
             jnp.asarray(cam.f * np.ones(2)), jnp.asarray(owner), jnp.asarray(origin))

    cands = []  # per body: dict with hypotheses
    for name, body in items:
        model = _body_model(name, body, max_hidden)
        n = len(model.markers)
        if num < 4:
            cands.append(dict(status=MatchStatus.TOO_FEW_BLOBS,
                              message=f"{name}: only {num} blobs detected; at least 4 are "
                                      f"needed"))
            continue
        extent = float(np.max(model.dist))
        z_min = cam.sid / m_hi
        slack = 1.0 + cam.max_slope * extent / z_min + 0.5 * extent / z_min
        rows, ranks, in_range = [], [], 0
        for batch in (model.quads, model.fallback):
            if batch:
                a, cnt, r = _body_hypotheses(model, batch, virt_j, virt_ok, dist_px, s_lo,
                                             s_hi, slack, 2.0 * gate, cam.fm,
                                             cam.hand, image)
                rows.append(a)
                ranks.append(cnt)
                in_range += r
            if sum(len(r) for r in rows):
                break
        assign = np.concatenate(rows) if rows else np.zeros((0, n), np.int64)
        rank = np.concatenate(ranks) if ranks else np.zeros(0, np.int64)
        if not len(assign):
            if in_range == 0:
                cands.append(dict(status=MatchStatus.OUT_OF_RANGE,
                                  message=f"{name}: no blob triple is consistent with the "
                                          f"body at a magnification in [{m_lo:.3g}, "
                                          f"{m_hi:.3g}] (check magnification, the geometry's "
                                          f"pixel spacing and the bead model's units: mm)"))
            else:
                cands.append(dict(status=MatchStatus.NOT_FOUND,
                                  message=f"{name}: no 4 blobs match the bead layout (the "
                                          f"body is hidden, outside the field, or fewer than "
                                          f"4 of its beads were detected)"))
            continue
        assign, first = np.unique(assign, axis=0, return_index=True)
        rank = rank[first]
        if len(assign) > max_hypotheses:
            keep = np.argsort(-rank, kind="stable")
            assign = assign[keep[:max_hypotheses]]
        mk = jnp.asarray(model.markers)
        # round 1: perspective poses of every 4-tuple, every bead matched with a loose gate
        # (a 4-point pose extrapolates roughly to the far beads). 20 Gauss-Newton steps: from
        # the scaled-orthographic start of 4 beads of a larger body, 5 steps can leave the
        # true 4-tuple 150 mm off in depth (then only a chance fit survives)
        pad = _pad(assign, max_hypotheses if len(assign) > 64 else 64, -1)
        q, t = _poses(body, blobs_pad, pad, geometry, 20)
        a1, _, s1 = _verify(mk, q, t, blobs_pad, blob_ok, geometry, max(3.0 * gate, 3.0),
                            sigma, gain)
        a1, s1 = np.asarray(a1)[:len(assign)], np.asarray(s1)[:len(assign)]
        s1 = np.where(np.isfinite(s1) & (np.count_nonzero(a1 >= 0, 1) >= 4), s1, -np.inf)
        # round 2: the best ones re-posed on all their inliers
        top = np.argsort(-s1, kind="stable")[:64]
        top = top[np.isfinite(s1[top])]
        if not len(top):
            cands.append(dict(status=MatchStatus.NOT_FOUND,
                              message=f"{name}: no hypothesis keeps 4 beads within "
                                      f"{gate:.2g} px of a blob after the perspective pose"))
            continue
        q, t = _poses(body, blobs_pad, _pad(a1[top], 64, -1), geometry, 6)
        a2, _, _ = _verify(mk, q, t, blobs_pad, blob_ok, geometry, gate, sigma, gain)
        # round 3: re-posed on the inliers at the likelihood gate
        a2 = np.asarray(a2)
        a2 = np.where(np.count_nonzero(a2 >= 0, 1)[:, None] >= 4, a2, _pad(a1[top], 64, -1))
        q, t = _poses(body, blobs_pad, a2, geometry, 6)
        a2, _, sc = _verify(mk, q, t, blobs_pad, blob_ok, geometry, gate, sigma, gain)
        a2, sc = np.asarray(a2)[:len(top)], np.asarray(sc)[:len(top)]
        sc = np.where(np.isfinite(sc) & (np.count_nonzero(a2 >= 0, 1) >= 4), sc, -np.inf)
        good = np.isfinite(sc)
        if not np.any(good):
            cands.append(dict(status=MatchStatus.NOT_FOUND,
                              message=f"{name}: no hypothesis keeps 4 beads within "
                                      f"{gate:.2g} px of a blob after the perspective pose"))
            continue
        a2, sc = a2[good], sc[good]
        a2, first = np.unique(a2, axis=0, return_index=True)
        sc = sc[first]
        order = np.argsort(-sc, kind="stable")
        cands.append(dict(status=None, assign=a2[order], score=sc[order], model=model))

    # 3. assignment across bodies, strongest first
    results: dict[int, BodyMatch] = {}
    claimed = np.zeros(num, bool)
    pending = [k for k, c in enumerate(cands) if c["status"] is None]
    for k, c in enumerate(cands):
        if c["status"] is not None:
            name, body = items[k]
            results[k] = empty(name, body, c["status"], c["message"])

    def rescore(c):
        a = c["assign"]
        lost = (a >= 0) & claimed[np.maximum(a, 0)]
        a = np.where(lost, -1, a)
        # the lost beads' share of the score (upper bound of what they added: the gain)
        s = c["score"] - gain * np.count_nonzero(lost, axis=1)
        s = np.where(np.count_nonzero(a >= 0, axis=1) >= 4, s, -np.inf)
        return a, s

    def decide(k):
        """Best labelling of body k under the current claims, and its margin."""
        a, s = rescore(cands[k])
        if not s.size or not np.isfinite(np.max(s)):
            return None, -np.inf
        best = a[int(np.argmax(s))]
        conflict = _conflicts(best, a) & np.isfinite(s)
        runner = float(np.max(s[conflict])) if np.any(conflict) else 0.0
        return best, float(np.max(s)) - max(runner, 0.0)

    while pending:
        # the most clearly identified body first: its blobs then drop out of the others'
        # runner-ups (a chance fit that borrows another body's beads is no rival once that
        # body has claimed them)
        decided = {k: decide(k) for k in pending}
        best_k = max(pending, key=lambda k: decided[k][1])
        best, margin = decided[best_k]
        if best is None:
            for k in pending:
                name, body = items[k]
                results[k] = empty(name, body, MatchStatus.NOT_FOUND,
                                   f"{name}: its candidate blobs all belong to other bodies")
            break
        pending.remove(best_k)
        name, body = items[best_k]
        results[best_k] = _finish(name, body, best, margin, blobs, ideal, geometry, sigma,
                                  gate, min_margin)
        if results[best_k].found:
            claimed[best[best >= 0]] = True
    return [results[k] for k in range(len(items))]


def _finish(name, body, assign, margin, blobs, ideal, geometry, sigma, gate, min_margin):
    n = len(assign)
    assign = np.array(assign)
    for _ in range(3):
        seen = assign >= 0
        px_ideal = np.where(seen[:, None], ideal[np.maximum(assign, 0)], np.nan)
        fit = solve_pose(body, px_ideal, geometry, sigma_px=sigma)
        # one bead off (two beads' shadows touching bias both centroids by tenths of a px):
        # drop the worst and solve again, up to twice, while 5 beads remain for the χ² test
        if int(fit.status) != Status.HIGH_RESIDUAL or np.count_nonzero(seen) <= 5:
            break
        res = np.linalg.norm(np.asarray(fit.residuals_px), axis=-1)
        assign[int(np.nanargmax(np.where(seen, res, np.nan)))] = -1
    status_core = int(fit.status)
    rms = float(fit.rms_px)
    conf = float(1.0 / (1.0 + math.exp(-min(margin, 700.0))))
    ninl = int(np.count_nonzero(seen))
    ambiguous = bool(margin < min_margin or status_core == Status.AMBIGUOUS)
    if status_core not in (Status.OK, Status.AMBIGUOUS):
        status = MatchStatus.LOW_CONFIDENCE
        msg = (f"{name}: the best labelling ({ninl} beads) does not fit at the noise level "
               f"({status_core!r}: rms {rms:.3g} px at sigma_px {sigma:.3g})")
    elif ambiguous:
        status = MatchStatus.AMBIGUOUS
        why = ("its pose has a mirror solution that fits as well"
               if status_core == Status.AMBIGUOUS else
               f"another labelling fits almost as well (margin {margin:.3g} < {min_margin:.3g})")
        msg = f"{name}: ambiguous: {why}; not guessed"
    else:
        status = MatchStatus.FOUND
        msg = (f"{name}: found {ninl} of {n} beads, rms {rms:.3g} px, margin {margin:.3g} "
               f"(log-likelihood ratio to the runner-up)")
    if status != MatchStatus.FOUND:
        return BodyMatch(name, _nan_pose(), np.full((n, 2), np.nan), np.full(n, -1), ninl, rms,
                         float(margin), conf, ambiguous, status, msg, fit, blobs)
    pixels = np.where(seen[:, None], blobs[np.maximum(assign, 0)], np.nan)
    return BodyMatch(name, fit.pose, pixels, np.where(seen, assign, -1), ninl, rms,
                     float(margin), conf, False, status, msg, fit, blobs)


def initial_pixels(image, bodies: Mapping[str, RigidBody], geometry: XrayGeometry, *,
                   detection: DetectionParams | None = None, distortion=None,
                   **kwargs) -> dict[str, np.ndarray]:
    """First-frame bead positions `{name: (n, 2)}` for `track(initial_px=None)`, from
    `find_bodies`; a `ValueError` naming every body that was not found confidently."""
    matches = find_bodies(image, dict(bodies), geometry, detection=detection,
                          distortion=distortion, **kwargs)
    bad = [m for m in matches if not m.found]
    if bad:
        raise ValueError("track: with initial_px=None the first frame's beads are found "
                         "automatically (find_bodies), but " + "; ".join(m.message for m in bad)
                         + ". Pass initial_px (the first-frame bead positions) for these "
                         "bodies, or check the geometry, the polarity and the bead models.")
    return {m.name: m.pixels for m in matches}
