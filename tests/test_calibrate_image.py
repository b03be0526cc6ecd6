"""Cage calibration from a radiograph: a few clicks, every bead detected (API and CLI)."""

import csv

import numpy as np
import pytest

import diffpose as dp
from diffpose import cli
from diffpose.simulate import ImagingParams, calibration_cage_phantom, simulate_cage_image


@pytest.fixture(scope="module")
def cage_image():
    params = ImagingParams(background="texture", photons_per_pixel=16000.0, exposure_s=0.0)
    cine = simulate_cage_image(params=params, seed=0)
    cage = calibration_cage_phantom()
    tf = cine.truth["fiducial"].centres_px[0]
    tc = cine.truth["control"].centres_px[0]
    rng = np.random.default_rng(0)
    fc = np.full(tf.shape, np.nan)
    cc = np.full(tc.shape, np.nan)
    fi, ci = [0, 9, 90, 99, 45], [0, 5, tc.shape[0] - 1]
    fc[fi] = np.round(tf[fi] + rng.normal(0, 1.5, (len(fi), 2)))
    cc[ci] = np.round(tc[ci] + rng.normal(0, 1.5, (len(ci), 2)))
    return cine, cage, fc, cc


def test_calibrate_from_image_recovers_the_geometry(cage_image):
    cine, cage, fc, cc = cage_image
    res = dp.calibrate_from_image(cine.frames[0], cage, fc, cc, pixel_spacing_mm=0.2)
    vis_f = cine.truth["fiducial"].visible[0] & ~cine.truth["fiducial"].overlapped[0]
    assert res.fiducial_found[vis_f].mean() > 0.97
    assert res.control_found.mean() > 0.9
    err = np.abs(res.fiducial_px - cine.truth["fiducial"].centres_px[0])[res.fiducial_found]
    assert np.median(err) < 0.05
    g, gt = res.calibration.geometry, cine.geometry
    pts = np.random.default_rng(1).uniform(-60, 60, (300, 3))
    d = np.asarray(dp.project(g, pts)) - np.asarray(dp.project(gt, pts))
    assert np.max(np.abs(d)) < 0.1  # unseen points in the cage volume, pixels
    assert abs(float(g.sid_mm) - 1100.0) < 1.0
    assert "beads detected" in res.report() and "8 clicked" in res.report()


def test_calibrate_from_image_errors(cage_image):
    cine, cage, fc, cc = cage_image
    few = fc.copy()
    few[np.isfinite(few[:, 0])] = np.nan
    few[0] = fc[0]
    with pytest.raises(ValueError, match="at least 4 fiducial"):
        dp.calibrate_from_image(cine.frames[0], cage, few, cc, pixel_spacing_mm=0.2)
    with pytest.raises(ValueError, match="one row per cage bead"):
        dp.calibrate_from_image(cine.frames[0], cage, fc[:5], cc)
    with pytest.raises(ValueError, match="2D"):
        dp.calibrate_from_image(cine.frames, cage, fc, cc)


def test_cli_calibrate_from_image(cage_image, tmp_path, capsys):
    cine, cage, fc, cc = cage_image
    dp.io.write_dicom(tmp_path / "cage.dcm", cine.frames, pixel_spacing_mm=(0.2, 0.2))
    with open(tmp_path / "cage.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["plane", "x_mm", "y_mm", "z_mm"])
        for plane, pts in (("fiducial", cage.fiducial_mm), ("control", cage.control_mm)):
            for p in np.asarray(pts):
                w.writerow([plane, *p])
    with open(tmp_path / "px.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["u_px", "v_px"])
        for u, v in np.concatenate([fc, cc]):
            w.writerow(["", ""] if np.isnan(u) else [u, v])
    out = tmp_path / "cal.json"
    assert cli.main(["calibrate", "--cage", str(tmp_path / "cage.csv"), "--pixels",
                     str(tmp_path / "px.csv"), "--image", str(tmp_path / "cage.dcm"),
                     "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "ImagerPixelSpacing" in text or "PixelSpacing" in text
    g = dp.load_geometry(out)
    assert abs(float(g.sid_mm) - 1100.0) < 1.0
