"""find_bodies: automatic bead identification (no clicks) on simulated radiographs."""

import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import diffpose as dp
from diffpose import simulate as sim

GEOMETRY = dp.XrayGeometry.from_sid(1100.0, 0.2, (1000, 1000))
# the calibrated centroid noise of these simulated frames: the measured detection error is
# 0.01-0.02 px, 0.05 px leaves a margin
SIGMA = 0.05
DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "xromm_pig_trial01"


def _rotation(rng):
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def bodies_of(kind, rng):
    if kind == "knee":
        return list(sim.knee_phantom(int(rng.integers(1000))))
    if kind == "stylus":
        return [sim.stylus_phantom().body, sim.skull_phantom(int(rng.integers(1000)))[0]]
    out = []
    for k in range(3):
        m = sim.knee_phantom(int(rng.integers(1000)), num_beads=5)[k % 2].markers_mm
        out.append(dp.RigidBody(m, 0.5, name=f"body{k}"))
    return out


def make_scene(kind, seed, *, clutter=20, hide=(1, 2), bodies=None, geometry=GEOMETRY,
               bones=0, faint=None):
    """Bodies at random orientations 700-800 mm from the source, 1-2 beads hidden per body
    (attenuation 0: not in the image) while ≥ 4 stay, `clutter` static beads of 0.4-0.8 mm
    elsewhere; all bead images ≥ 12 px apart; `bones` cortical capsules (8-16 mm, hollow)
    crossing the field, over which beads may lie; `faint=(body, bead, factor)`: that bead's
    attenuation times `factor`. Returns (image, bodies, truth)."""
    rng = np.random.default_rng(seed)
    bodies = bodies_of(kind, rng) if bodies is None else bodies
    rows, cols = geometry.shape
    items, truth, placed = [], {}, []
    for b in bodies:
        m = np.asarray(b.markers_mm)
        n = len(m)
        for _ in range(2000):
            q = _rotation(rng)
            z = rng.uniform(700.0, 800.0)
            xy = rng.uniform(-60.0, 60.0, 2) * z / 1100.0
            r = np.asarray(dp.Pose(q, np.zeros(3)).rotation_matrix())
            pose = dp.Pose(q, np.array([xy[0], xy[1], z]) - r @ m.mean(0))
            px = np.asarray(dp.project(geometry, pose.apply(m)))
            if not np.all((px > 20) & (px < np.array([cols, rows]) - 20)):
                continue
            allpx = np.concatenate(placed + [px])
            d = np.linalg.norm(allpx[:, None] - allpx[None], axis=2) + 99 * np.eye(len(allpx))
            if d.min() > 12:
                break
        placed.append(px)
        k = min(int(rng.integers(hide[0], hide[1] + 1)), n - 4)
        hidden = rng.choice(n, k, replace=False)
        mu = np.full(n, sim.MU_PER_MM["tantalum"])
        mu[hidden] = 0.0
        if faint is not None and faint[0] == len(items):
            mu[faint[1]] *= faint[2]
        items.append(sim.SceneBody.of(b, pose, mu_per_mm=mu))
        visible = np.ones(n, bool)
        visible[hidden] = False
        truth[b.name] = (pose, px, visible)
    pts, allpx = [], np.concatenate(placed)
    while len(pts) < clutter:
        u = rng.uniform(20, [cols - 20, rows - 20])
        if np.min(np.linalg.norm(allpx - u, axis=1)) < 12:
            continue
        z = rng.uniform(650.0, 850.0)
        pts.append([(u[0] - (cols - 1) / 2) * 0.2 * z / 1100, (u[1] - (rows - 1) / 2) * 0.2 * z
                    / 1100, z])
        allpx = np.concatenate([allpx, u[None]])
    if clutter:
        items.append(sim.SceneBody("clutter", np.array(pts), rng.uniform(0.4, 0.8, clutter),
                                   dp.Pose(np.array([1.0, 0, 0, 0]), np.zeros(3))))
    if bones:
        caps = []
        for _ in range(bones):
            a = np.r_[rng.uniform(-70, 70, 2), rng.uniform(720, 780)]
            d = rng.normal(size=3)
            d[2] *= 0.2
            d /= np.linalg.norm(d)
            caps.append(sim.Capsule(tuple(a - 80 * d), tuple(a + 80 * d), rng.uniform(8, 16),
                                    inner_radius_mm=rng.uniform(4, 7)))
        items.append(sim.SceneBody("bones", np.array([[0.0, 0.0, 750.0]]), 0.1,
                                   dp.Pose(np.array([1.0, 0, 0, 0]), np.zeros(3)),
                                   mu_per_mm=0.0, anatomy=tuple(caps)))
    params = sim.ImagingParams(background="anatomy" if bones else "texture", exposure_s=0.0)
    frames, _ = sim.render_frames(geometry, items, params, seed)
    return frames[0], bodies, truth


def check(match, truth, tol_px=1.0):
    """(correct, wrong-and-confident) for one BodyMatch against the scene's truth."""
    pose, px, visible = truth[match.name]
    seen = np.all(np.isfinite(match.pixels), axis=1)
    if not match.found:
        return False, False
    ok = (np.all(np.linalg.norm(match.pixels[seen] - px[seen], axis=1) < tol_px)
          and not np.any(seen & ~visible) and seen.sum() >= 4)
    return bool(ok), not ok


def rotation_error_deg(a, b):
    ra, rb = np.asarray(a.rotation_matrix()), np.asarray(b.rotation_matrix())
    c = (np.trace(ra.T @ rb) - 1) / 2
    return math.degrees(math.acos(np.clip(c, -1, 1)))


@pytest.mark.parametrize("kind,seed", [
    ("knee", 0), ("knee", 1), ("stylus", 2), ("three", 3),
    # regressions, each lost a body: a femur's true 4-tuple left 150 mm off in depth by 5
    # Gauss-Newton steps from the scaled-orthographic start (knee 6); a skull whose 4
    # visible beads form only thin triangles, which the quadruple family skipped (stylus 3);
    # a stylus ball 1.6x the detection radius split in two by detection (stylus 4)
    ("knee", 6), ("stylus", 3), ("stylus", 4)])
def test_identifies_every_body(kind, seed):
    image, bodies, truth = make_scene(kind, seed)
    matches = dp.find_bodies(image, bodies, GEOMETRY, sigma_px=SIGMA)
    assert [m.name for m in matches] == [b.name for b in bodies]
    for m in matches:
        correct, _ = check(m, truth)
        assert correct, m.message
        pose, _, visible = truth[m.name]
        assert m.num_inliers == visible.sum()
        assert np.all(np.isnan(m.pixels[~visible]))
        assert np.all(m.blob_index[~visible] == -1)
        assert rotation_error_deg(m.pose, pose) < 1.0
        assert np.linalg.norm(np.asarray(m.pose.translation_mm - pose.translation_mm)) < 5.0
        assert m.confidence > 0.999 and m.margin > 9 and not m.ambiguous
        assert m.rms_px < 0.5
        assert int(m.fit.status) == dp.Status.OK


def test_a_face_on_triangle_has_a_second_quadruple():
    """Regression: body2's one intact quadruple (bead 2 hidden) had its triangle seen
    face-on, where the two mirror poses coincide and POSIT followed the wrong one; only a
    chance fit was left, and it was reported FOUND. Every hidden set now keeps two
    quadruples (same beads, another triangle)."""
    image, bodies, truth = make_scene("three", 84)
    matches = {m.name: m for m in dp.find_bodies(image, bodies, GEOMETRY, sigma_px=SIGMA)}
    assert check(matches["body2"], truth) == (True, False), matches["body2"].message
    assert not any(check(m, truth)[1] for m in matches.values())


def test_unordered_bead_list_and_array_types():
    image, bodies, truth = make_scene("knee", 5)
    perm = np.random.default_rng(0).permutation(8)
    as_lists = {b.name: np.asarray(b.markers_mm)[perm] for b in bodies}
    ref = dp.find_bodies(image, bodies, GEOMETRY, sigma_px=SIGMA)
    ro = image.copy()
    ro.setflags(write=False)
    for img in (ro, jnp.asarray(image)):
        out = dp.find_bodies(img, as_lists, GEOMETRY, sigma_px=SIGMA)
        for r, o in zip(ref, out):
            assert o.found and o.name == r.name
            np.testing.assert_allclose(o.pixels, r.pixels[perm], atol=1e-9)
    # precomputed blobs as NumPy, read-only NumPy and JAX give the same result
    blobs = ref[0].blobs_px.copy()
    blobs.setflags(write=False)
    for b in (blobs, jnp.asarray(blobs)):
        out = dp.find_bodies(image, bodies, GEOMETRY, blobs_px=b, sigma_px=SIGMA)
        for r, o in zip(ref, out):
            np.testing.assert_allclose(o.pixels, r.pixels, atol=1e-9)


def test_symmetric_layout_is_ambiguous_not_guessed():
    # a regular tetrahedron: every even permutation of its beads is a rotation, so the image
    # cannot say which bead is which
    tet = 15.0 * np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
    sym = dp.RigidBody(tet, 0.5, name="tetra")
    image, bodies, truth = make_scene("knee", 7, bodies=[sym] + list(sim.knee_phantom(3)),
                                      hide=(0, 0))
    matches = {m.name: m for m in dp.find_bodies(image, bodies, GEOMETRY, sigma_px=SIGMA)}
    t = matches["tetra"]
    assert t.status == dp.MatchStatus.AMBIGUOUS and t.ambiguous and not t.found
    assert np.all(np.isnan(t.pixels)) and "ambiguous" in t.message
    assert t.margin < 9
    for name in ("femur", "tibia"):
        assert check(matches[name], truth)[0]


def test_bad_input_gives_statuses_not_exceptions():
    image, bodies, truth = make_scene("knee", 11)
    blank = np.zeros_like(image)
    for m in dp.find_bodies(blank, bodies, GEOMETRY, sigma_px=SIGMA):
        assert m.status == dp.MatchStatus.NO_BLOBS and "no blobs" in m.message
        assert np.all(np.isnan(m.pixels)) and np.all(np.isnan(np.asarray(m.pose.translation_mm)))
    few = truth["femur"][1][:3]
    for m in dp.find_bodies(image, bodies, GEOMETRY, blobs_px=few):
        assert m.status == dp.MatchStatus.TOO_FEW_BLOBS and "3 blobs" in m.message
    # blobs too far apart for any magnification in the range: no hypothesis at all
    corners = np.array([[0.0, 0], [999, 0], [0, 999], [999, 999], [500, 500]])
    for m in dp.find_bodies(image, bodies, GEOMETRY, blobs_px=corners):
        assert m.status == dp.MatchStatus.OUT_OF_RANGE and "magnification" in m.message
    # a magnification range far from the true one: nothing is reported as found
    for m in dp.find_bodies(image, bodies, GEOMETRY, magnification=(5.0, 6.0), radius_px=3.7,
                            sigma_px=SIGMA):
        assert not m.found and np.all(np.isnan(m.pixels)) and m.message
    # a body that is not in the image at all (every bead hidden): the others are still found
    absent = dp.RigidBody(np.asarray(sim.knee_phantom(99)[0].markers_mm), 0.5, name="absent")
    out = {m.name: m for m in dp.find_bodies(image, bodies + [absent], GEOMETRY, sigma_px=SIGMA)}
    assert out["absent"].status in (dp.MatchStatus.NOT_FOUND, dp.MatchStatus.LOW_CONFIDENCE,
                                    dp.MatchStatus.AMBIGUOUS)
    assert not out["absent"].found and np.all(np.isnan(out["absent"].pixels))
    assert out["femur"].found and out["tibia"].found


def test_argument_errors():
    image, bodies, _ = make_scene("knee", 12, clutter=0)
    with pytest.raises(ValueError, match="image must be a 2D"):
        dp.find_bodies(image[None], bodies, GEOMETRY)
    with pytest.raises(ValueError, match="differs from the geometry"):
        dp.find_bodies(image[:500], bodies, GEOMETRY)
    with pytest.raises(TypeError, match="geometry must be an XrayGeometry"):
        dp.find_bodies(image, bodies, None)
    with pytest.raises(TypeError, match="bodies must be"):
        dp.find_bodies(image, 3, GEOMETRY)
    with pytest.raises(ValueError, match="two bodies are named"):
        dp.find_bodies(image, [bodies[0], bodies[0]], GEOMETRY)
    with pytest.raises(ValueError, match="magnification"):
        dp.find_bodies(image, bodies, GEOMETRY, magnification=(2.0, 1.0))
    with pytest.raises(ValueError, match="sigma_px"):
        dp.find_bodies(image, bodies, GEOMETRY, sigma_px=-1)
    with pytest.raises(TypeError, match="body 'x' must be a RigidBody or an"):
        dp.find_bodies(image, {"x": np.zeros((4, 2))}, GEOMETRY)
    with pytest.raises(ValueError, match="blobs_px must have shape"):
        dp.find_bodies(image, bodies, GEOMETRY, blobs_px=np.zeros((4, 3)))
    with pytest.raises(TypeError, match="size_evidence must be True or False"):
        dp.find_bodies(image, bodies, GEOMETRY, size_evidence="yes")
    for odds in (0.0, -1.0, np.nan, np.inf):
        with pytest.raises(ValueError, match="presence_odds"):
            dp.find_bodies(image, bodies, GEOMETRY, presence_odds=odds)


def test_distortion_model_is_applied():
    # blobs given in a distorted image: with the model they are undistorted before matching
    image, bodies, truth = make_scene("knee", 13)
    ref = dp.find_bodies(image, bodies, GEOMETRY, sigma_px=SIGMA)
    blobs = ref[0].blobs_px
    shift = np.array([3.0, -2.0])

    class Shift:
        def distort(self, px):
            return np.asarray(px) + shift

        def undistort(self, px):
            return np.asarray(px) - shift

    out = dp.find_bodies(image, bodies, GEOMETRY, blobs_px=blobs + shift, distortion=Shift(),
                          sigma_px=SIGMA)
    for r, o in zip(ref, out):
        assert o.found
        np.testing.assert_allclose(o.pixels, r.pixels + shift, atol=1e-9)
        np.testing.assert_allclose(np.asarray(o.pose.translation_mm),
                                   np.asarray(r.pose.translation_mm), atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("kind,least", [("knee", 0.97), ("stylus", 0.78), ("three", 0.95)])
def test_monte_carlo_identification_rate(kind, least):
    """Seed-fixed: 20 frames of each scene: none wrong and confident, and at least the rate
    measured (benchmarks/bench_find_bodies.py, 100 frames at sigma_px 0.05, with the bead-size
    evidence: knee 100%, stylus + skull 88% with 9.5% inherently symmetric, 3 x 5 beads
    99.3%) less ~2 standard errors (these 20 frames: 100%, 90%, 98.3%). A regression guard;
    the stylus' near-symmetric square keeps that scene below the issue's 99% (see
    docs/find_bodies.md)."""
    correct = wrong = total = 0
    for seed in range(20):
        image, bodies, truth = make_scene(kind, 1000 + seed)
        for m in dp.find_bodies(image, bodies, GEOMETRY, sigma_px=SIGMA):
            c, w = check(m, truth)
            correct += c
            wrong += w
            total += 1
    assert wrong == 0
    assert correct >= least * total, f"{correct}/{total}"


@pytest.mark.slow
def test_a_body_that_is_not_in_the_image_is_not_found_on_clutter():
    """Seed-fixed: 12 frames of each scene with its last body left out of the image but looked
    for. Any three blobs fit three beads exactly and of the many triples tried some fourth
    bead lands on a blob by chance: scored against "not in the image" = 0, such chance fits
    were FOUND with margins up to 67 (measured on 30 frames each: the knee's tibia 7, the
    skull 8, a 5-bead body 2). Against what a chance fit scores (three beads' gain and the
    log of the triples tried) none is; the bodies that are there are still found."""
    found = correct = total = 0
    for kind in ("knee", "stylus", "three"):
        for seed in range(12):
            bodies = bodies_of(kind, np.random.default_rng(seed))
            image, _, truth = make_scene(kind, seed, bodies=bodies[:-1])
            matches = dp.find_bodies(image, bodies, GEOMETRY, sigma_px=SIGMA)
            found += matches[-1].found
            assert np.all(np.isnan(matches[-1].pixels)) or matches[-1].found
            correct += sum(check(m, truth)[0] for m in matches[:-1])
            total += len(matches) - 1
    assert found == 0
    assert correct >= 0.9 * total, f"{correct}/{total}"


def test_four_beads_alone_need_a_prior_of_presence():
    """The skull of this frame shows 4 beads and no rival labelling: its evidence against a
    chance fit of clutter is 6.5 (< min_margin 9), so by default it is NOT_FOUND with a
    message saying why; told that it is in the frame (`presence_odds=100`, what `track`'s
    start passes) it is found, correctly, with the margin larger by log(100)."""
    image, bodies, truth = make_scene("stylus", 1)
    plain = {m.name: m for m in dp.find_bodies(image, bodies, GEOMETRY, sigma_px=SIGMA)}
    told = {m.name: m for m in dp.find_bodies(image, bodies, GEOMETRY, sigma_px=SIGMA,
                                              presence_odds=100.0)}
    assert plain["skull"].status == dp.MatchStatus.NOT_FOUND
    assert "chance fit" in plain["skull"].message and "presence_odds" in plain["skull"].message
    assert check(told["skull"], truth)[0], told["skull"].message
    assert told["skull"].num_inliers == 4
    assert told["skull"].margin == pytest.approx(plain["skull"].margin + np.log(100.0), abs=1e-6)


@pytest.mark.parametrize("kind,seed", [("knee", 0), ("three", 1)])
def test_identifies_bodies_over_bone(kind, seed):
    """Beads over four hollow cortical capsules (bone edges through the beads' background
    rings, the size values' hardest case short of compression): every body found, said to be
    in the frame as at the start of tracking (a 4-bead body of the 3 x 5 frame is 8.4 clearer
    than a chance fit, below `min_margin`, at the default `presence_odds`)."""
    image, bodies, truth = make_scene(kind, seed, bones=4)
    for m in dp.find_bodies(image, bodies, GEOMETRY, sigma_px=SIGMA, presence_odds=100.0):
        assert check(m, truth)[0], m.message


def test_bead_sizes_resolve_rival_labellings_made_of_clutter():
    """Three bodies of 5 beads, one hidden each: a 4-bead body is checked by only 2 geometric
    degrees of freedom, and in this frame chance 4-tuples of clutter (beads of 0.4-0.8 mm)
    fit body0's and body1's layouts within `min_margin`. Their blobs' attenuation does not
    agree with four 1 mm beads at the hypothesised depths; the true beads' does."""
    image, bodies, truth = make_scene("three", 18)
    without = dp.find_bodies(image, bodies, GEOMETRY, sigma_px=SIGMA, size_evidence=False)
    assert [m.status for m in without[:2]] == [dp.MatchStatus.AMBIGUOUS] * 2
    with_sizes = dp.find_bodies(image, bodies, GEOMETRY, sigma_px=SIGMA)
    for m in with_sizes:
        assert check(m, truth)[0], m.message
    for a, b in zip(without, with_sizes):
        assert b.margin > a.margin


def _jpeg(image, quality=75):
    """The frame scaled to 8 bits and JPEG-compressed (as the benchmark's --jpeg)."""
    cv2 = pytest.importorskip("cv2")
    f8 = np.clip(image.astype(np.float64) / image.max() * 255, 0, 255).astype(np.uint8)
    return cv2.imdecode(cv2.imencode(".jpg", f8, [cv2.IMWRITE_JPEG_QUALITY, quality])[1], 0)


def test_compressed_frame_over_bone_strongest_blobs_first():
    """8-bit JPEG (quality 75) over four bones: ~50 block artefacts pass the detection
    threshold at 6-16 robust SDs against the beads' 150-500. Among all blobs, chance
    4-tuples with artefacts rival the true labellings (measured: 3 x 5 beads identified in
    10% of such frames); `find_bodies` first identifies among the blobs of at least a tenth
    of the strongest beads' contrast (measured 100%). The same blobs passed as `blobs_px`
    (no contrasts: one pass over all) leave bodies unidentified in this frame. As at the start
    of tracking, the bodies are said to be in the frame (`presence_odds=100`): a 4-bead body
    of this frame is otherwise no clearer than a chance fit."""
    image, bodies, truth = make_scene("three", 3, bones=4)
    image = _jpeg(image)
    matches = dp.find_bodies(image, bodies, GEOMETRY, sigma_px=SIGMA, presence_odds=100.0)
    for m in matches:
        assert check(m, truth)[0], m.message
    blobs = matches[0].blobs_px
    assert len(blobs) > 15 + 20 + 30  # the artefacts are there
    flat = dp.find_bodies(image, bodies, GEOMETRY, sigma_px=SIGMA, blobs_px=blobs,
                          presence_odds=100.0)
    assert not all(check(m, truth)[0] for m in flat)
    assert not any(check(m, truth)[1] for m in flat)  # unsure, never wrong


def test_a_faint_bead_of_a_found_body_is_completed():
    """One bead at 3% of the others' attenuation (contrast 19 robust SDs against ~300) is
    below the strong-blob cut: the body is identified on its four strong beads, then the
    faint one is matched to its blob (within the likelihood gate of its projection) and the
    pose refined on all five."""
    image, bodies, truth = make_scene("three", 2, hide=(0, 0), faint=(0, 1, 0.03))
    px = truth["body0"][1]
    matches = dp.find_bodies(image, bodies, GEOMETRY, sigma_px=SIGMA)
    blobs = matches[0].blobs_px
    assert np.min(np.linalg.norm(blobs - px[1], axis=1)) < 0.5  # the faint bead is detected
    for m in matches:
        assert check(m, truth)[0], m.message
        assert m.num_inliers == 5, m.message
    assert np.linalg.norm(matches[0].pixels[1] - px[1]) < 0.5


def test_a_rival_that_takes_another_bodys_beads_pays_for_them():
    """The margin is a ratio of whole-scene likelihoods. In the strong blobs of this
    compressed frame body0's runner-up labelling takes two of body1's beads and body1's
    takes one of body0's: per body both margins were ~2 (each body AMBIGUOUS, each waiting
    for the other to be decided first). A rival that takes another body's beads costs that
    body's evidence (net of what a chance fit would score), and both are found (said to be
    in the frame, as at the start of tracking)."""
    from diffpose.images._find import _detect_at_radii, _strong_blobs

    image, bodies, truth = make_scene("three", 7, bones=4)
    image = _jpeg(image)
    blobs, contrast = _detect_at_radii(image, [0.5 * np.sqrt(1.1 * 2.0) / 0.2], min_contrast=6.0,
                                       max_blobs=200)
    strong = _strong_blobs(contrast, 15)
    assert strong is not None
    for m in dp.find_bodies(image, bodies, GEOMETRY, sigma_px=SIGMA, blobs_px=blobs[strong],
                            presence_odds=100.0):
        assert check(m, truth)[0], m.message
        assert m.margin > 9.0


def _real_video(cam):
    """The example video's camera `cam`: `(marker names, frames)`, the frames an iterator of
    `(index, grey image, XMALab points (n, 2), NaN where untracked)`."""
    cv2 = pytest.importorskip("cv2")
    import csv

    with open(DATA / "trial01_2dpts.csv") as fh:
        rows = list(csv.reader(fh))
    header, values = rows[0], np.array(rows[1:], dtype=float)
    cols = [k for k, h in enumerate(header) if f"_cam{cam}_" in h]
    names = [header[k].rsplit("_cam", 1)[0] for k in cols[::2]]

    def frames():
        cap = cv2.VideoCapture(str(next(DATA.glob(f"*cam{cam}_reduced.avi"))))
        try:
            for f in range(len(values)):
                ok, frame = cap.read()
                assert ok
                yield f, cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), values[f, cols].reshape(-1, 2)
        finally:
            cap.release()

    return names, frames()


@pytest.mark.skipif(not DATA.exists(), reason="../shared/data/xromm_pig_trial01 is absent")
def test_real_video_bead_sizes_agree_within_each_body():
    """On the real intensifier video the size values of the beads XMALab tracked agree within
    each body (jaw, skull) to a spread of ~0.3 (measured median per frame over all 25 frames:
    0.26 camera 1, 0.34 camera 2; no calibration, so without the depth term), and most other
    blobs (food specks, bone) lie beyond two such spreads of the jaw's level (measured
    72-78%): the evidence exists on real frames, not only in the simulator. Every third
    frame is checked."""
    from diffpose.images._sizes import SizeEvidence, blob_attenuation

    params = dp.DetectionParams(polarity="dark")
    for cam in (1, 2):
        names, frames = _real_video(cam)
        groups = [[i for i, n in enumerate(names) if n.startswith("Skull") == skull]
                  for skull in (False, True)]
        sds, apart = [], []
        for f, grey, pts in frames:
            if f % 3:  # every third frame (9 of 25) keeps the test short
                continue
            blobs = dp.detect_blobs(grey, 2.5, params=params, max_blobs=200)
            x = blob_attenuation(grey, blobs, 2.5, "dark")
            d = np.linalg.norm(pts[:, None] - blobs[None], axis=2)
            d = np.where(np.isfinite(d), d, np.inf)
            assign = np.where(d.min(axis=1) < 2.0, d.argmin(axis=1), -1)
            evidence = SizeEvidence(x)
            sds.append(evidence.calibrate([(assign[g], np.ones(len(g)), np.full(len(g), 0.5))
                                           for g in groups]))
            level = np.nanmedian(x[assign[groups[0]]])
            others = np.delete(x, assign[assign >= 0])
            others = others[np.isfinite(others)]
            apart.append(np.mean(np.abs(others - level) > 2 * sds[-1]))
        assert np.median(sds) < 0.45, f"camera {cam}: {np.median(sds):.3f}"
        assert np.mean(apart) > 0.6, f"camera {cam}: {np.mean(apart):.2f}"


@pytest.mark.skipif(not DATA.exists(), reason="../shared/data/xromm_pig_trial01 is absent")
def test_real_video_blobs_match_xmalab_points():
    """On the real intensifier video the first stage (full-frame detection) must contain
    every bead XMALab tracked (within 2 px), so that identification has its beads to work
    with: issue 12's target is 99% of them in every frame of each camera. No calibration or 3D
    bead model exists for this video: the identification itself cannot be checked on it (see
    docs/find_bodies.md).

    Half of each frame is the blank area outside the intensifier's circular field or
    saturated soft tissue, where the filter response is exactly 0: counted in the noise
    estimate it made the MAD 0 and the threshold too high for the faintest beads (4 of 250 in
    camera 1, 1 in camera 2 were missed)."""
    params = dp.DetectionParams(polarity="dark")
    for cam in (1, 2):
        found = total = 0
        _, frames = _real_video(cam)
        for _, grey, pts in frames:
            blobs = dp.detect_blobs(grey, 2.5, params=params, max_blobs=200)
            pts = pts[np.all(np.isfinite(pts), axis=1)]
            d = np.linalg.norm(pts[:, None] - blobs[None], axis=2).min(axis=1)
            found += int(np.count_nonzero(d < 2.0))
            total += len(pts)
        assert total == 250
        # measured: 250 of 250 in both cameras (98.4% and 99.6% before the fix)
        assert found / total >= 0.99, f"camera {cam}: {found}/{total}"


@pytest.mark.skipif(not DATA.exists(), reason="../shared/data/xromm_pig_trial01 is absent")
def test_real_video_has_no_faint_population_for_strongest_first():
    """Strongest-blobs-first changes nothing on the real intensifier video: its beads stand
    8-25 robust SDs among other blobs of 6-18, no blob falls below a tenth of the strongest
    beads' contrast, so `find_bodies` makes one pass over all blobs there (measured: every
    frame of both cameras). Every third frame is checked."""
    from diffpose.images._find import _detect_at_radii, _strong_blobs

    params = dp.DetectionParams(polarity="dark")
    for cam in (1, 2):
        names, frames = _real_video(cam)
        for f, grey, _ in frames:
            if f % 3:
                continue
            _, contrast = _detect_at_radii(grey, [2.5], params=params, min_contrast=6.0,
                                           max_blobs=200)
            assert _strong_blobs(contrast, len(names)) is None, (cam, f)


def test_track_starts_by_itself_on_a_knee_cine():
    """`track` with no initial positions: find_bodies gives the first frame's beads."""
    seq = sim.knee_flexion_sequence(fps=30, cycles=0.3, seed=4)
    frames, truth = sim.render_frames(seq.geometry, seq, sim.ImagingParams(), seed=7)
    tr = dp.track(frames, seq.bodies, seq.geometry, fps=seq.fps)
    for name in ("femur", "tibia"):
        assert np.all(tr.status[name] == dp.TrackStatus.TRACKED), tr.summary()
        vis = truth[name].visible & ~truth[name].overlapped
        e = np.where(vis[..., None], tr.centroids_px[name] - truth[name].centres_px, np.nan)
        assert np.sqrt(np.nanmean(e ** 2)) < 0.1
    # a body that is not in the frames: a clear error naming it
    ghost = dp.RigidBody(np.asarray(sim.knee_phantom(5)[0].markers_mm) + 500.0, 0.5,
                         name="ghost")
    with pytest.raises(ValueError, match="ghost"):
        dp.track(frames[:2], list(seq.bodies.values()) + [ghost], seq.geometry, fps=seq.fps)


def test_nearest_blob_map_matches_brute_force():
    """`_owner_map` (the fourth-bead lookup): every pixel's nearest blob, also for blobs
    outside the image (undistorted centroids can be) and with invalid blobs left out."""
    from diffpose.images._hypotheses import _owner_map

    rng = np.random.default_rng(0)
    ideal = np.concatenate([rng.uniform(0, 300, (40, 2)), [[-30.0, 50.0], [340.0, 310.0]]])
    ok = np.ones(len(ideal), bool)
    ok[3] = False
    owner, origin = _owner_map(ideal, ok, (300, 320))
    assert owner.shape[0] % 64 == 0 and owner.shape[1] % 64 == 0
    assert origin[0] <= -30 - 32 and origin[0] + owner.shape[1] >= 340 + 32
    q = rng.uniform([-60, -20], [380, 360], (2000, 2))
    cell = np.rint(q - origin).astype(int)
    got = owner[cell[:, 1], cell[:, 0]]
    d = np.linalg.norm(np.rint(q)[:, None] - np.rint(ideal[ok])[None], axis=2)
    want = np.flatnonzero(ok)[d.argmin(1)]
    # ties between equidistant blobs may go either way; OpenCV's labelled distance transform
    # uses a 5x5 chamfer mask, exact where it matters (a tolerance of a few px), ~1 %
    # off in the nearest label tens of px from any blob
    tie = np.sort(d, axis=1)[:, 1] - d.min(1) < 1e-9
    near = d.min(1) < 10.0
    assert near.sum() > 50
    assert np.all((got == want) | tie | ~near)
    assert np.mean((got == want) | tie) > 0.97
    assert not np.any(got == 3)
    empty, _ = _owner_map(ideal, np.zeros(len(ideal), bool), (300, 320))
    assert np.all(empty == -1)


def test_two_bead_sizes_are_detected_at_their_own_radii():
    from diffpose.images._find import _radius_groups

    assert _radius_groups(np.array([3.7, 3.7, 3.9, 5.9, 5.9])) == [3.7, 5.9]
    assert _radius_groups(np.array([3.0, 3.5])) == [3.25]
    with pytest.raises(ValueError, match="positive"):
        _radius_groups(np.array([0.0]))
    # the stylus scene: 1.59 mm balls and 1 mm beads, every visible bead within 0.05 px
    image, bodies, truth = make_scene("stylus", 4)
    for m in dp.find_bodies(image, bodies, GEOMETRY, sigma_px=SIGMA):
        px, vis = truth[m.name][1], truth[m.name][2]
        d = np.linalg.norm(px[vis][:, None] - m.blobs_px[None], axis=2).min(1)
        assert np.all(d < 0.05), (m.name, d)


def test_the_blob_cap_keeps_the_strongest_of_every_bead_size():
    """Blobs of the detection radii (stylus balls and skull beads) are merged and then cut to
    `max_blobs` by contrast, not in radius order (cut in that order, the smaller beads' blobs
    came last and went first: a JPEG frame of more than 200 blobs lost the skull's beads)."""
    from diffpose.images._find import _detect_at_radii, _radius_groups

    image, bodies, _ = make_scene("stylus", 4)
    r_mm = np.concatenate([np.atleast_1d(np.asarray(b.radius_mm, float)) for b in bodies])
    radii = _radius_groups(r_mm * np.sqrt(1.1 * 2.0) / 0.2)
    assert len(radii) == 2
    full, c_full = _detect_at_radii(image, radii, min_contrast=6.0, max_blobs=200)
    assert np.all(np.diff(c_full) <= 0)
    k = 12
    cut, c_cut = _detect_at_radii(image, radii, min_contrast=6.0, max_blobs=k)
    np.testing.assert_allclose(c_cut, c_full[:k])
    np.testing.assert_allclose(cut, full[:k])
