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
   inlier when it adds evidence. The blobs' integrated attenuation must also agree with the
   beads' sizes at the depths the pose gives them (`_sizes.py`): a chance 4-tuple of clutter
   rarely holds four blobs of one bead size.
4. **Assignment across bodies.** The body whose best hypothesis has the largest margin over
   its runner-up is decided first; its blobs are taken out of every other body's hypotheses
   and their margins recomputed before the next is decided (a blob goes to one body).
5. **Confidence.** `margin` is a log-likelihood ratio of scene explanations: the body's best
   hypothesis, the other undecided bodies then explained as well as each can be, against
   its best *conflicting* one (another blob for some bead) or "not in the image" (score 0),
   the others again explained as well as they then can be: a rival that takes another
   body's beads pays for that body's evidence. `confidence = 1 / (1 + e^{-margin})`. A body
   whose runner-up is within `min_margin` (near-symmetric bead layouts, a mirror pose that
   fits as well) is reported `AMBIGUOUS` with no pixels rather than guessed.
6. **Refinement.** `solve_pose` on all inliers at the calibrated noise; its χ² test and
   mirror check must pass too (a failed χ² test drops the worst bead and solves again, up
   to twice, while 5 beads remain).
7. **Strongest blobs first.** Where the frame holds blobs far fainter than its strongest
   (compression blocks, noise over bone), 2-6 run on the strong blobs first; a body found
   there takes its faint beads from the rest, and only the bodies not found are searched
   among all blobs (`_strong_blobs`).

Conventions: pixels `(u, v)` = (column, row), the centre of the top-left pixel is `(0, 0)`;
mm; poses world-from-body.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import jax.numpy as jnp
import numpy as np

from ..estimate import Status, solve_pose
from ..geometry import Pose, RigidBody, XrayGeometry, pixel_distortion
from ..geometry.so3 import rotation_entries
from ._detect import DetectionParams, _detect_scored
from ._find_result import BodyMatch, MatchStatus
from ._hypotheses import (
    _body_hypotheses,
    _body_model,
    _bucket,
    _Cam,
    _owner_map,
    _pad,
    _poses,
    _rotations_to_z,
    _verify,
)
from ._sizes import SizeEvidence, blob_attenuation

__all__ = ["BodyMatch", "MatchStatus", "find_bodies"]

# `presence_odds` where the user has said the bodies are in the frame (`track`'s start)
START_PRESENCE_ODDS = 100.0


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
    """`detect_blobs` at each radius, merged, with each blob's contrast (its peak LoG response
    in robust SDs), strongest first. Bodies with beads of different sizes (a stylus' 1.6 mm
    balls and 1 mm tantalum beads) are each detected at their own scale: a bead much larger
    than `radius_px` has its centroid biased by the refinement's background ring lying on
    the bead. A blob of a smaller scale within the larger radius of a larger-scale blob is
    the same bead and dropped, unless two or more of them fall there (two small beads that
    the larger scale merged: then the merged blob is dropped instead)."""
    kept, kc = _detect_scored(img, radii[-1], **kw)
    for r in reversed(radii[:-1]):
        small, sc = _detect_scored(img, r, **kw)
        if not len(kept) or not len(small):
            kept, kc = (kept, kc) if len(kept) else (small, sc)
            continue
        near = np.linalg.norm(small[:, None] - kept[None], axis=2) < radii[-1]
        merged = np.count_nonzero(near, axis=0) >= 2
        keep_small = ~np.any(near[:, ~merged], axis=1)
        kept = np.concatenate([kept[~merged], small[keep_small]])
        kc = np.concatenate([kc[~merged], sc[keep_small]])
    # strongest first over all radii, then the cap (cut in radius order, the smaller beads'
    # blobs came last and went first: a JPEG frame of > 200 blobs lost the skull's beads)
    order = np.argsort(-kc, kind="stable")
    limit = kw.get("max_blobs", len(kept))
    return kept[order][:limit], kc[order][:limit]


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
                max_hypotheses: int = 1024, size_evidence: bool = True,
                presence_odds: float = 1.0) -> list[BodyMatch]:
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
        size_evidence: score each labelling also by how well its blobs' integrated
            attenuation agrees with the beads' sizes and depths (`r³ / z²`, one material per
            body), at the spread measured in this frame (`_sizes.py`). Turn off for bodies
            whose `radius_mm` is not known (an unordered bead list gets 0.5 mm for all:
            equal sizes, which is what the term then assumes).
        presence_odds: prior odds that each body is in the image at all. A body's best
            labelling must beat "not in the image" by `min_margin`, and a chance fit of
            clutter is what "not in the image" produces: any three blobs fit three beads
            exactly (a pose has 6 degrees of freedom), and of the many triples tried some
            fourth bead lands on a blob by chance. So the labelling's evidence against
            absence is its score less three beads' gain and the log of the number of
            triples tried (for 4 beads among 25-35 blobs at sigma_px 0.05: one bead's gain,
            ~17, against 8-12): four beads alone hardly show that a body is there; five or
            more do. Where the body is known to be in the frame (the start of tracking:
            `initial_pixels` passes 100), say so here; the margins against rival
            labellings are unchanged.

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
    log_prior = math.log(_positive(presence_odds, "presence_odds"))
    if not math.isfinite(log_prior):
        raise ValueError(f"find_bodies: presence_odds must be finite; got {presence_odds!r}.")
    if not isinstance(size_evidence, (bool, np.bool_)):
        raise TypeError(f"find_bodies: size_evidence must be True or False; got "
                        f"{size_evidence!r}.")
    cam = _Cam(geometry)
    if radius_px is None:
        r_mm = np.concatenate([np.atleast_1d(np.asarray(b.radius_mm, np.float64))
                               for _, b in items])
        radii = _radius_groups(r_mm * math.sqrt(m_lo * m_hi) / float(np.mean(cam.spacing)))
    else:
        radii = [_positive(radius_px, "radius_px")]

    # 1. blobs
    if blobs_px is None:
        blobs, contrast = _detect_at_radii(img, radii, params=detection,
                                           min_contrast=min_contrast, max_blobs=max_blobs,
                                           mask=mask)
    else:
        blobs = np.array(blobs_px, dtype=np.float64)
        if blobs.ndim != 2 or blobs.shape[1] != 2:
            raise ValueError(f"find_bodies: blobs_px must have shape (k, 2); got {blobs.shape}.")
        blobs = blobs[np.all(np.isfinite(blobs), axis=1)]
        contrast = None
    blobs = np.asarray(blobs, np.float64).reshape(-1, 2)
    ideal = blobs if distortion is None or not len(blobs) else np.asarray(
        distortion.undistort(blobs), np.float64)
    num = len(blobs)
    polarity = (detection or DetectionParams()).polarity
    att = (blob_attenuation(img, blobs, radii[-1], polarity) if size_evidence
           else np.full(num, np.nan))
    if num == 0:
        return [_empty(nm, b, blobs, MatchStatus.NO_BLOBS, f"{nm}: no blobs detected in the "
                       f"image (check polarity {polarity!r}, radius_px "
                       f"{', '.join(f'{r:.3g}' for r in radii)} and min_contrast)")
                for nm, b in items]
    s_lo, s_hi = m_lo / float(np.max(cam.spacing)), m_hi / float(np.min(cam.spacing))
    run = dict(cam=cam, geometry=geometry, shape=img.shape, scale=(s_lo, s_hi),
               magnification=(m_lo, m_hi), sigma=sigma, odds=odds, max_hidden=max_hidden,
               max_hypotheses=max_hypotheses, min_margin=min_margin, log_prior=log_prior)

    # strongest blobs first: where the frame also holds many blobs far fainter than its
    # strongest ones (compression blocks, noise over bone: chance 4-tuples among them make
    # rivals of the true labelling), the bodies are first identified among the strong blobs
    # alone; what is found there confidently is completed with the faint blobs (a faint bead
    # of a found body) and claimed, and only the rest is searched among all blobs
    strong = _strong_blobs(contrast, sum(len(b.markers_mm) for _, b in items))
    results: dict[int, BodyMatch] = {}
    claimed = np.zeros(num, bool)
    if strong is not None:
        sub = np.flatnonzero(strong)
        first = _identify(list(enumerate(items)), blobs[sub], ideal[sub], att[sub],
                          np.zeros(len(sub), bool), **run)
        order = sorted(first, key=lambda k: -first[k].margin)
        for k in order:
            if first[k].found:
                results[k] = _complete(items[k][1], first[k], sub, blobs, ideal, claimed, **run)
                claimed[results[k].blob_index[results[k].blob_index >= 0]] = True
    rest = [(k, it) for k, it in enumerate(items) if k not in results]
    if rest:
        results.update(_identify(rest, blobs, ideal, att, claimed, **run))
    return [results[k] for k in range(len(items))]


def _strong_blobs(contrast, num_beads, ratio=0.1):
    """The blobs of at least `ratio` times the typical contrast of the strongest `num_beads`
    blobs (as many as the bodies have beads), or None when that leaves out none (the usual
    frame) or leaves fewer than 4. Measured: beads of simulated frames 150-500 robust SDs,
    8-bit JPEG block artefacts over bone 6-16; the real intensifier video's beads 8-25
    among blobs of 6-18 (no faint population: the rule leaves it alone)."""
    if contrast is None or len(contrast) < 5:
        return None
    top = np.sort(contrast)[::-1][:max(num_beads, 4)]
    strong = contrast >= ratio * float(np.median(top))
    return strong if 4 <= np.count_nonzero(strong) < len(contrast) else None


def _bead_positions(quat, trans, markers):
    """World positions `(H, n, 3)` of the beads under poses `quat (H, 4)` / `(4,)` and
    `trans (H, 3)` / `(3,)`, in NumPy (eager JAX ops would compile for every count H)."""
    q = np.atleast_2d(np.asarray(quat, np.float64))
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    rot = np.array(rotation_entries(tuple(q[:, k] for k in range(4))))  # (3, 3, H)
    return (np.einsum("ijh,nj->hni", rot, np.asarray(markers, np.float64))
            + np.atleast_2d(np.asarray(trans, np.float64))[:, None])


def _empty(name, body, blobs, status, message):
    n = body.markers_mm.shape[0]
    return BodyMatch(name, _nan_pose(), np.full((n, 2), np.nan), np.full(n, -1), 0,
                     math.nan, 0.0, 0.0, False, status, message, None, blobs)


def _gain(num, shape, sigma, odds):
    """Per-bead evidence of a matched blob (log odds against clutter of density
    `num / area`) and the likelihood gate it implies."""
    density = max(num, 4) / float(shape[0] * shape[1])
    gain = math.log(odds / (2.0 * math.pi * sigma ** 2 * density))
    if gain <= 0:
        gain = 1.0
    return gain, sigma * math.sqrt(2.0 * gain)


def _complete(body, match, sub, blobs, ideal, claimed, *, cam, geometry, sigma, min_margin,
              shape, odds, **_):
    """A body found among the strong blobs `sub`, in terms of all blobs: each bead left
    unmatched takes the nearest unclaimed blob within the likelihood gate of its projection
    (a faint bead of the body), then the pose is refined again (`_finish`); the strong-blob
    labelling is kept when the completed one does not pass."""
    assign = np.where(match.blob_index >= 0, sub[np.maximum(match.blob_index, 0)], -1)
    _, gate = _gain(len(blobs), shape, sigma, odds)
    pred = cam.project(_bead_positions(match.pose.quaternion_wxyz, match.pose.translation_mm,
                                       body.markers_mm)[0])
    free = ~claimed
    free[assign[assign >= 0]] = False
    added = False
    for i in np.flatnonzero(assign < 0):
        if not np.all(np.isfinite(pred[i])) or not np.any(free):
            continue
        d = np.linalg.norm(ideal - pred[i], axis=1)
        d = np.where(free & np.isfinite(d), d, np.inf)
        j = int(np.argmin(d))
        if d[j] < gate:
            assign[i], free[j], added = j, False, True
    if added:
        done = _finish(match.name, body, assign, match.margin, blobs, ideal, geometry, sigma,
                       gate, min_margin)
        if done.found:
            return done
    pixels = np.where((assign >= 0)[:, None], blobs[np.maximum(assign, 0)], np.nan)
    return dataclasses.replace(match, blob_index=assign, pixels=pixels, blobs_px=blobs)


def _identify(items, blobs, ideal, att, claimed, *, cam, geometry, shape, scale,
              magnification, sigma, odds, max_hidden, max_hypotheses, min_margin, log_prior):
    """Steps 2-6 for the bodies `items` (`(index, (name, body))`) among `blobs` (`ideal`:
    undistorted; `att`: their size values; `claimed`: blobs already taken by other bodies).
    Returns `{index: BodyMatch}`."""
    ok_blob = np.all(np.isfinite(ideal), axis=1)
    num = len(blobs)
    s_lo, s_hi = scale
    m_lo, m_hi = magnification
    sizes = SizeEvidence(att)
    gain, gate = _gain(num, shape, sigma, odds)

    # 2. hypotheses per body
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
    owner, origin = _owner_map(ideal, ok_blob, shape)
    image = (jnp.asarray(rot_pad), jnp.asarray(blobs_pad), jnp.asarray(cam.pp),
             jnp.asarray(cam.f * np.ones(2)), jnp.asarray(owner), jnp.asarray(origin))

    cands = []  # per body: dict with hypotheses
    for _, (name, body) in items:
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
        # each bead's depth along the detector normal (its image scale f / z), for the size
        # evidence
        world = _bead_positions(q[:len(top)], t[:len(top)], model.markers)
        depth = (world - cam.source) @ cam.frame[2]
        sc = np.where(np.isfinite(sc) & (np.count_nonzero(a2 >= 0, 1) >= 4), sc, -np.inf)
        good = np.isfinite(sc)
        if not np.any(good):
            cands.append(dict(status=MatchStatus.NOT_FOUND,
                              message=f"{name}: no hypothesis keeps 4 beads within "
                                      f"{gate:.2g} px of a blob after the perspective pose"))
            continue
        a2, sc, depth = a2[good], sc[good], depth[good]
        a2, first = np.unique(a2, axis=0, return_index=True)
        sc, depth = sc[first], depth[first]
        order = np.argsort(-sc, kind="stable")
        # what "not in the image" scores: three beads fit exactly, and the best of the
        # `in_range` triples tried may find a fourth by chance (look-elsewhere)
        null = 3.0 * gain + math.log(max(in_range, 1)) - log_prior
        cands.append(dict(status=None, assign=a2[order], score=sc[order], depth=depth[order],
                          radius=np.broadcast_to(np.asarray(body.radius_mm, np.float64),
                                                 (n,)), model=model, null=null))

    # 3. assignment across bodies, strongest first
    results: dict[int, BodyMatch] = {}
    claimed = np.array(claimed, bool)
    pending = [k for k, c in enumerate(cands) if c["status"] is None]
    for k, c in enumerate(cands):
        if c["status"] is not None:
            name, body = items[k][1]
            results[k] = _empty(name, body, blobs, c["status"], c["message"])

    # the spread of the size values: from each body's geometrically best labelling (nearly
    # always its true beads), pooled over the bodies of this frame
    sizes.calibrate([(c["assign"][0], c["depth"][0], c["radius"]) for c in cands
                     if c["status"] is None])

    def rescore(c, taken):
        """Labellings of candidate set `c` with the blobs `taken` dropped, and their scores
        relative to "not in the image" (`c["null"]`, what a chance fit scores)."""
        a = c["assign"]
        lost = (a >= 0) & taken[np.maximum(a, 0)]
        a = np.where(lost, -1, a)
        # the lost beads' share of the score (upper bound of what they added: the gain)
        s = c["score"] - gain * np.count_nonzero(lost, axis=1)
        s = s + sizes(a, c["depth"], c["radius"]) - c["null"]
        s = np.where(np.count_nonzero(a >= 0, axis=1) >= 4, s, -np.inf)
        return a, s

    def others_best(k, labelling):
        """What the other pending bodies can still explain once body k takes `labelling`:
        each one's best score over "not in the image" (at least 0) with those blobs taken
        from it (their conflicts among each other are not resolved here)."""
        taken = claimed.copy()
        taken[labelling[labelling >= 0]] = True
        total = 0.0
        for j in pending:
            if j != k:
                s = rescore(cands[j], taken)[1]
                total += max(float(np.max(s)), 0.0) if s.size else 0.0
        return total

    def decide(k):
        """Best labelling of body k under the current claims, and its margin: the
        log-likelihood ratio of the scene with it against the scene with the best
        conflicting labelling of k (or k absent), the other pending bodies explained as
        well as each then can (a rival that would take another body's beads costs that
        body's evidence)."""
        a, s = rescore(cands[k], claimed)
        if not s.size or not np.isfinite(np.max(s)):
            return None, -np.inf, False
        i = int(np.argmax(s))
        best = a[i]
        top = float(s[i]) + others_best(k, best)
        free = others_best(k, np.full(1, -1))  # k absent: the others unconstrained by it
        runner = free
        conflict = np.flatnonzero(_conflicts(best, a) & np.isfinite(s))
        for r in conflict[np.argsort(-s[conflict], kind="stable")]:
            if float(s[r]) + free <= runner:  # taking blobs only lowers the others' share
                break
            runner = max(runner, float(s[r]) + others_best(k, a[r]))
        return best, top - runner, runner == free

    while pending:
        # the most clearly identified body first: its blobs then drop out of the others'
        # runner-ups (a chance fit that borrows another body's beads is no rival once that
        # body has claimed them)
        decided = {k: decide(k) for k in pending}
        best_k = max(pending, key=lambda k: decided[k][1])
        best, margin, chance = decided[best_k]
        if best is None:
            for k in pending:
                name, body = items[k][1]
                results[k] = _empty(name, body, blobs, MatchStatus.NOT_FOUND,
                                   f"{name}: its candidate blobs all belong to other bodies")
            break
        pending.remove(best_k)
        name, body = items[best_k][1]
        results[best_k] = _finish(name, body, best, margin, blobs, ideal, geometry, sigma,
                                  gate, min_margin, chance)
        if results[best_k].found:
            claimed[best[best >= 0]] = True
    return {items[k][0]: results[k] for k in results}


def _finish(name, body, assign, margin, blobs, ideal, geometry, sigma, gate, min_margin,
            chance=False):
    """The refined pose of the chosen labelling and its status; `chance`: the runner-up was
    "not in the image" (a chance fit of clutter), not another labelling."""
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
    elif margin < min_margin and chance:
        status = MatchStatus.NOT_FOUND
        msg = (f"{name}: not found: the best labelling ({ninl} beads) is no clearer evidence "
               f"than a chance fit of clutter would be (margin {margin:.3g} < "
               f"{min_margin:.3g}); more visible beads, presence_odds if the body is known "
               f"to be in the image, or initial_px")
        ambiguous = False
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
    # the user says these bodies are in the frame: a 4-bead fit needs no more evidence of
    # presence (its rivals must still be beaten by min_margin)
    kwargs.setdefault("presence_odds", START_PRESENCE_ODDS)
    matches = find_bodies(image, dict(bodies), geometry, detection=detection,
                          distortion=distortion, **kwargs)
    bad = [m for m in matches if not m.found]
    if bad:
        raise ValueError("track: with initial_px=None the first frame's beads are found "
                         "automatically (find_bodies), but " + "; ".join(m.message for m in bad)
                         + ". Pass initial_px (the first-frame bead positions) for these "
                         "bodies, or check the geometry, the polarity and the bead models.")
    return {m.name: m.pixels for m in matches}
