"""diffpose.simulate phantoms and simulated cines: stylus, skull, cage, grid, knee occlusion."""

import dataclasses

import numpy as np
import pytest

import diffpose as dp
from diffpose.calibrate import CalibrationCage
from diffpose.simulate import (
    STYLUS_BALL_RADIUS_MM,
    ImagingParams,
    Renderer,
    SimulatedCine,
    cage_scene,
    cage_view_geometry,
    calibration_cage_phantom,
    grid_phantom,
    knee_flexion_sequence,
    knee_occluder,
    simulate_cage_image,
    simulate_grid_image,
    simulate_knee_cine,
    simulate_stylus_cine,
    skull_phantom,
    stylus_phantom,
    stylus_sequence,
)


def test_stylus_phantom_layout():
    s = stylus_phantom()
    m = np.asarray(s.body.markers_mm)
    assert m.shape == (5, 3) and s.body.name == "stylus"
    np.testing.assert_allclose(s.body.radius_mm, 1.59 / 2)
    assert STYLUS_BALL_RADIUS_MM == pytest.approx(0.795)
    # four balls at the lower vertices of a 20 mm cube (a 20 mm square), the fifth 10 mm
    # from one vertex
    d = np.linalg.norm(m[:4, None] - m[None, :4], axis=-1)[np.triu_indices(4, 1)]
    np.testing.assert_allclose(np.sort(d), [20, 20, 20, 20, 20 * np.sqrt(2), 20 * np.sqrt(2)])
    assert np.min(np.linalg.norm(m[:4] - m[4], axis=1)) == pytest.approx(10.0)
    # the tip: 85 mm from the cube along the pointer, a 3.18 mm ball
    assert np.linalg.norm(s.tip_mm - m[:4].mean(0)) == pytest.approx(85.0)
    assert s.tip_radius_mm == pytest.approx(1.59)
    pose = dp.Pose.from_rotvec(np.array([0.3, -0.2, 0.5]), np.array([5.0, 6.0, 700.0]))
    np.testing.assert_allclose(s.tip_world(pose), np.asarray(pose.apply(s.tip_mm[None]))[0])
    names = [b.name for b in s.scene(pose)]
    assert names == ["stylus", "stylus_tip"]


def test_skull_phantom_is_seeded_and_spread():
    body, anatomy = skull_phantom(0)
    m = np.asarray(body.markers_mm)
    assert m.shape == (6, 3) and body.name == "skull"
    np.testing.assert_allclose(body.radius_mm, 0.5)
    d = np.linalg.norm(m[:, None] - m[None], axis=-1)[np.triu_indices(6, 1)]
    assert d.min() >= 12.0
    sv = np.linalg.svd(m - m.mean(0), compute_uv=False)
    assert sv[2] / sv[0] >= 0.2
    np.testing.assert_array_equal(m, np.asarray(skull_phantom(0)[0].markers_mm))
    assert not np.allclose(m, np.asarray(skull_phantom(1)[0].markers_mm))
    assert len(anatomy) >= 2
    with pytest.raises(TypeError, match="seed"):
        skull_phantom(1.5)


def test_cage_image_truth_is_projection():
    cage = calibration_cage_phantom()
    assert isinstance(cage, CalibrationCage)
    geom = cage_view_geometry()
    np.testing.assert_allclose(np.asarray(geom.source_mm), [0, 0, -900.0])
    cine = simulate_cage_image(cage, geom, seed=1)
    assert cine.frames.shape == (1, 1000, 1000)
    for name, pts in (("fiducial", cage.fiducial_mm), ("control", cage.control_mm)):
        t = cine.truth[name]
        np.testing.assert_allclose(t.centres_px[0], np.asarray(dp.project(geom, pts)),
                                   atol=1e-9)
        assert t.visible.all()
    # The rendered beads are where the truth says (noise-free centroids).
    r = Renderer(geom, cage_scene(cage), dataclasses.replace(
        cine.params, background="flat", scatter_fraction=0.0, response="linear"))
    absorb = 1.0 - r.expected(0) / r._gain
    fid, ctl = cine.truth["fiducial"].centres_px[0], cine.truth["control"].centres_px[0]
    near = np.linalg.norm(fid[:, None] - ctl[None], axis=-1).min(1)
    isolated = fid[near > 14.0]
    assert isolated.shape[0] > 80
    for u, v in isolated[::9]:
        iu, iv = int(round(u)), int(round(v))
        w = absorb[iv - 6:iv + 7, iu - 6:iu + 7].astype(np.float64)
        vv, uu = np.mgrid[iv - 6:iv + 7, iu - 6:iu + 7]
        np.testing.assert_allclose([(uu * w).sum() / w.sum(), (vv * w).sum() / w.sum()],
                                   [u, v], atol=0.01)
    with pytest.raises(ValueError, match="beyond"):
        cage_view_geometry(1200.0, 1100.0)


def test_grid_phantom_and_intensifier_image():
    grid = grid_phantom((5, 7), 12.0)
    assert grid.points_mm.shape == (35, 3) and grid.shape == (5, 7)
    np.testing.assert_allclose(np.diff(np.unique(grid.points_mm[:, 0])), 12.0)
    np.testing.assert_allclose(grid.points_mm.mean(0), 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="overlap"):
        grid_phantom((3, 3), 1.0, 0.6)
    cine = simulate_grid_image(seed=0)
    dist = cine.params.distortion
    assert dist is not None and cine.params.polarity == "dark"
    t = cine.truth["grid"]
    ideal = cine.extras["ideal_px"]
    np.testing.assert_allclose(t.centres_px[0], dist.distort(ideal), atol=1e-9)
    # beads near the edge of the circular field are flagged, the rest visible
    assert 0.8 < t.visible.mean() < 1.0
    rho = np.linalg.norm(t.centres_px[0] - np.array(dist.centre_px), axis=1)
    assert np.all(t.visible[0][rho < 0.9 * cine.params.field_radius_px])


def test_stylus_sequence_truth():
    seq = stylus_sequence(num_targets=3, dwell_s=1.0, move_s=1.0, seed=2)
    assert seq.num_frames == int(np.floor((3 * 2.0 - 1.0) * 15)) + 1
    np.testing.assert_allclose(np.diff(seq.times_s), 1 / 15)
    tip = seq.stylus.tip_world(seq.stylus_pose)
    np.testing.assert_allclose(tip, seq.tip_world_mm, atol=1e-9)
    # resting on the targets (up to the tremor) during the dwell frames
    first = seq.dwell & (seq.times_s < 1.0)
    err = np.linalg.norm(seq.tip_world_mm[first] - seq.targets_world_mm[0], axis=1)
    assert err.max() < 1.0
    assert (~seq.dwell).sum() > 20  # it moves between targets
    # the stylus stays outside the skull (radius 84 mm with the scalp)
    centre = np.asarray(seq.skull_pose.translation_mm)
    pts = np.asarray(seq.stylus_pose.apply(seq.stylus.body.markers_mm))
    assert np.linalg.norm(pts - centre, axis=-1).min() > 84.0


def test_stylus_cine_low_dose():
    seq = stylus_sequence(num_targets=2, dwell_s=0.4, move_s=0.6, seed=0)
    cine = simulate_stylus_cine(seq, seed=3)
    assert isinstance(cine, SimulatedCine)
    assert cine.frames.dtype == np.uint8 and cine.frames.shape == (seq.num_frames, 1000, 1000)
    assert set(cine.truth) == {"stylus", "stylus_tip", "skull"}
    assert all(t.visible.all() for t in cine.truth.values())
    meta = cine.dicom_metadata()
    assert meta["FrameTime"] == pytest.approx(1000 / 15)
    assert meta["BitsStored"] == 8 and meta["NumberOfFrames"] == seq.num_frames
    assert meta["DistanceSourceToDetector"] == pytest.approx(1100.0)
    assert 650 < meta["DistanceSourceToPatient"] < 800
    bare = cine.dicom_metadata(geometry_tags=False)
    assert "PixelSpacing" not in bare and "DistanceSourceToDetector" not in bare
    assert bare["FrameTime"] == meta["FrameTime"]
    # Balls stand out of the low-dose noise (bright beads): peak vs local background.
    img = cine.frames[0].astype(float)
    for u, v in np.rint(cine.truth["stylus"].centres_px[0]).astype(int):
        bg = np.median(img[v - 12:v + 13, u - 12:u + 13])
        assert img[v - 1:v + 2, u - 1:u + 2].mean() > bg + 30
    np.testing.assert_allclose(cine.extras["tip_world_mm"], seq.tip_world_mm)


def test_knee_cine_occlusion():
    seq = knee_flexion_sequence(cycles=0.5)
    occ = knee_occluder(seq, bead=2, num_frames=4)
    assert occ.occluder and occ.name == "occluder"
    params = ImagingParams.flat_panel()
    cine = simulate_knee_cine(seq, params, occlusion=True, occluded_bead=2)
    hidden = np.flatnonzero(~cine.truth["femur"].visible[:, 2])
    assert hidden.size == 4
    np.testing.assert_array_equal(np.diff(hidden), 1)  # one contiguous gap
    assert cine.truth["tibia"].visible.all()
    # The hidden bead is swamped by the dense ball: no bead peak above the shadow.
    def excess(k):
        u, v = np.rint(cine.truth["femur"].centres_px[k, 2]).astype(int)
        img = cine.frames[k].astype(float)
        return img[v - 1:v + 2, u - 1:u + 2].mean() - np.median(img[v - 6:v + 7, u - 6:u + 7])

    seen = excess(0)
    assert seen > 300  # a bright bead when visible
    assert abs(excess(hidden[hidden.size // 2])) < 0.15 * seen
    assert set(cine.bodies) == {"femur", "tibia"}
    assert cine.frame_time_s == pytest.approx(1 / 30)
    with pytest.raises(ValueError, match="bead"):
        knee_occluder(seq, bead=9)


def test_knee_cine_intensifier_style():
    seq = knee_flexion_sequence(cycles=0.05)
    cine = simulate_knee_cine(seq, intensifier=True, seed=4)
    p = cine.params
    assert p.polarity == "dark" and p.distortion is not None and p.field_radius_px
    assert cine.frames.shape[1:] == (500, 500) and cine.frames.max() <= 1023
    t = cine.truth["femur"]
    assert np.all((2 * t.radius_px >= 2.0) & (2 * t.radius_px <= 4.0))  # 2-4 px beads
    assert t.visible[0].sum() >= 6
    # truth = distorted projection in the new geometry
    ideal = np.asarray(dp.project(cine.geometry, seq.femur_pose.apply(seq.femur.markers_mm)))
    np.testing.assert_allclose(t.centres_px, p.distortion.distort(ideal), atol=1e-9)
    img = cine.frames[0].astype(float)
    assert img[0, 0] == 0  # outside the circular field
    dark = []
    for (u, v), vis in zip(np.rint(t.centres_px[0]).astype(int), t.visible[0]):
        if vis:
            dark.append(np.median(img[v - 5:v + 6, u - 5:u + 6]) - img[v - 1:v + 2,
                                                                        u - 1:u + 2].mean())
    assert np.median(dark) > 30  # dark beads
