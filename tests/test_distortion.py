"""Distortion models: OpenCV agreement, round trips, gradients at the centre, jit/vmap."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffpose.geometry import BrownConrady, IntensifierDistortion

K = np.array([[800.0, 0.0, 319.5], [0.0, 790.0, 239.5], [0.0, 0.0, 1.0]])
F, C = K.diagonal()[:2], K[:2, 2]
BROWN = [BrownConrady(-0.2, 0.05), BrownConrady(-0.28, 0.09, -0.01, 1.2e-3, -8e-4),
         BrownConrady(0.1, -0.02, 0.003, -5e-4, 2e-4)]
INTENSIFIER = IntensifierDistortion([510.0, 488.0], 500.0, [0.06, 0.01], [0.03, -0.01],
                                    [1e-3, -2e-3])


def _field(shape=(480, 640), n=25):
    u, v = np.meshgrid(np.linspace(0, shape[1] - 1, n), np.linspace(0, shape[0] - 1, n))
    return np.stack([u.ravel(), v.ravel()], axis=-1)


@pytest.mark.parametrize("model", BROWN)
def test_brown_matches_opencv_project_points(model):
    rng = np.random.default_rng(1)
    x = rng.uniform(-0.45, 0.45, (200, 2))
    pts = np.column_stack([x, np.ones(len(x))])
    uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, model.to_opencv())
    ours = np.asarray(model.distort_projection(C + F * x, F, C))
    np.testing.assert_allclose(ours, uv[:, 0], atol=1e-9, rtol=0)


@pytest.mark.parametrize("model", BROWN)
def test_brown_undistort_matches_opencv(model):
    rng = np.random.default_rng(2)
    x = rng.uniform(-0.45, 0.45, (200, 2))
    distorted_px = np.asarray(model.distort_projection(C + F * x, F, C))
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 1000, 1e-16)
    cv = cv2.undistortPoints(distorted_px[:, None], K, model.to_opencv(), criteria=crit)[:, 0]
    ours = np.asarray(model.undistort((distorted_px - C) / F))
    np.testing.assert_allclose(ours, cv, atol=1e-9, rtol=0)
    np.testing.assert_allclose(ours, x, atol=1e-12, rtol=0)


@pytest.mark.parametrize("model", BROWN)
def test_brown_round_trip_over_the_image(model):
    px = _field()
    back = np.asarray(model.distort_projection(model.undistort_pixels(px, F, C), F, C))
    np.testing.assert_allclose(back, px, atol=1e-9, rtol=0)
    fwd = np.asarray(model.undistort_pixels(model.distort_projection(px, F, C), F, C))
    np.testing.assert_allclose(fwd, px, atol=1e-9, rtol=0)


def test_intensifier_round_trip_over_the_field():
    px = _field((1000, 1000), 41)
    back = np.asarray(INTENSIFIER.distort(INTENSIFIER.undistort(px)))
    np.testing.assert_allclose(back, px, atol=1e-9, rtol=0)
    fwd = np.asarray(INTENSIFIER.undistort(INTENSIFIER.distort(px)))
    np.testing.assert_allclose(fwd, px, atol=1e-9, rtol=0)


def test_intensifier_physics():
    """Pincushion moves rim points outwards; S-distortion turns them towards +v from +u."""
    c = np.asarray(INTENSIFIER.centre_px)
    pin = IntensifierDistortion(c, 500.0, [0.05])
    p = c + np.array([400.0, 0.0])
    q = np.asarray(pin.distort(p))
    np.testing.assert_allclose(q - c, [400.0 * (1 + 0.05 * 0.8**2), 0.0], atol=1e-9)
    s = IntensifierDistortion(c, 500.0, (), [0.02])
    q = np.asarray(s.distort(p))
    theta = 0.02 * 0.8
    np.testing.assert_allclose(q - c, 400.0 * np.array([np.cos(theta), np.sin(theta)]),
                               atol=1e-9)
    # the centre is a fixed point
    np.testing.assert_allclose(np.asarray(INTENSIFIER.distort(c)), c, atol=1e-12)


@pytest.mark.parametrize("model_kind", ["brown", "intensifier"])
def test_gradients_finite_at_centre(model_kind):
    if model_kind == "brown":
        model, centre = BROWN[1], jnp.zeros(2)
    else:
        model, centre = INTENSIFIER, INTENSIFIER.centre_px

    def f_points(p):
        return model.distort(p)

    def f_params(v):
        return model.with_vector(v).distort(centre)

    def g_inv(p):
        return model.undistort(p)

    for jac in (jax.jacfwd(f_points)(centre), jax.jacrev(f_points)(centre),
                jax.jacfwd(f_params)(model.to_vector()), jax.jacrev(f_params)(model.to_vector()),
                jax.jacfwd(g_inv)(centre)):
        assert np.all(np.isfinite(np.asarray(jac)))
    np.testing.assert_allclose(np.asarray(jax.jacfwd(f_points)(centre)), np.eye(2), atol=1e-12)


def test_intensifier_parameter_gradients_match_finite_differences():
    p = jnp.array([[800.0, 300.0], [120.0, 700.0], [500.0, 500.0]])
    v0 = INTENSIFIER.to_vector()

    def f(v):
        return jnp.sum(INTENSIFIER.with_vector(v).distort(p) ** 2)

    g = np.asarray(jax.grad(f)(v0))
    eps = 1e-6 * np.maximum(1.0, np.abs(np.asarray(v0)))
    fd = np.array([(f(v0.at[i].add(e)) - f(v0.at[i].add(-e))) / (2 * e)
                   for i, e in enumerate(eps)])
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-4)


def test_jit_and_vmap_agree_with_eager():
    px = jnp.asarray(_field((1000, 1000), 7))
    eager = INTENSIFIER.undistort(px)
    jitted = jax.jit(lambda m, x: m.undistort(x))(INTENSIFIER, px)
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(eager), atol=1e-12)
    models = jax.tree_util.tree_map(lambda a: jnp.stack([a, a * 0.5]), INTENSIFIER)
    vm = jax.vmap(lambda m: m.distort(px))(models)
    loop = [IntensifierDistortion(INTENSIFIER.centre_px * s, INTENSIFIER.radius_px * s,
                                  INTENSIFIER.k * s, INTENSIFIER.s * s,
                                  INTENSIFIER.p * s).distort(px) for s in (1.0, 0.5)]
    np.testing.assert_allclose(np.asarray(vm), np.asarray(jnp.stack(loop)), atol=1e-12)
    # batch shapes are kept
    assert BROWN[0].distort(jnp.zeros((3, 4, 2))).shape == (3, 4, 2)
    assert INTENSIFIER.undistort(jnp.zeros((2, 5, 2)) + 500.0).shape == (2, 5, 2)


def test_no_inverse_beyond_the_fold_is_nan():
    """Barrel distortion folds back beyond r = 1/sqrt(3|k1|): a distorted radius above the
    maximum has no inverse, and comes back NaN rather than a wrong number."""
    m = BrownConrady(-0.5)
    r_max = 1.0 / np.sqrt(1.5)
    rd_max = r_max * (1 - 0.5 * r_max**2)
    out = np.asarray(m.undistort(jnp.array([[1.2 * rd_max, 0.0], [0.5 * rd_max, 0.0]])))
    assert np.all(np.isnan(out[0]))
    assert np.all(np.isfinite(out[1]))


def test_float32_works():
    m = IntensifierDistortion(np.float32([500, 500]), np.float32(500), np.float32([0.05]),
                              np.float32([0.02]))
    px = jnp.asarray(_field((1000, 1000), 9), jnp.float32)
    out = m.undistort(px)
    assert out.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(m.distort(out)), np.asarray(px), atol=1e-2)


def test_opencv_coefficient_conversion_and_bad_input():
    m = BrownConrady.from_opencv([-0.2, 0.05, 1e-3, -2e-3, 0.01])
    assert (float(m.k1), float(m.k2), float(m.p1), float(m.p2), float(m.k3)) == \
        (-0.2, 0.05, 1e-3, -2e-3, 0.01)
    np.testing.assert_array_equal(m.to_opencv(), [-0.2, 0.05, 1e-3, -2e-3, 0.01])
    assert float(BrownConrady.from_opencv([0.1, 0, 0, 0]).k3) == 0.0
    with pytest.raises(ValueError, match="rational k4-k6"):
        BrownConrady.from_opencv([0.1, 0, 0, 0, 0, 0.2, 0, 0])
    with pytest.raises(ValueError, match="at least"):
        BrownConrady.from_opencv([0.1, 0])
    with pytest.raises(ValueError, match="k1 must be a scalar"):
        BrownConrady(k1=[0.1, 0.2])
    with pytest.raises(ValueError, match="centre_px must be"):
        IntensifierDistortion([1.0, 2.0, 3.0], 100.0)
    with pytest.raises(ValueError, match="radius_px must be positive"):
        IntensifierDistortion([1.0, 2.0], -1.0)
    with pytest.raises(ValueError, match="p must be None"):
        IntensifierDistortion([1.0, 2.0], 10.0, p=[1.0])
    with pytest.raises(ValueError, match="non-negative integer"):
        IntensifierDistortion.identity([0, 0], 1.0, radial_terms=-1)
    ident = IntensifierDistortion.identity([0, 0], 100.0, 3, 2, tangential=True)
    assert ident.parameter_names == ("centre_u_px", "centre_v_px", "k1", "k2", "k3", "s1", "s2",
                                     "p1", "p2")
    np.testing.assert_allclose(np.asarray(ident.distort(jnp.array([30.0, -40.0]))), [30, -40])


_round_trip = jax.jit(lambda m, p: m.distort(m.undistort(p)))


@pytest.mark.parametrize("kind", ["brown", "intensifier"])
def test_round_trip_property_over_random_models(kind):
    """distort ∘ undistort = identity for random moderate models over the whole field."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    coef = st.floats(-1.0, 1.0)

    @settings(max_examples=25, deadline=None, derandomize=True)
    @given(coef, coef, coef, coef, coef)
    def check(a, b, c, d, e):
        if kind == "brown":
            m = BrownConrady(0.25 * a, 0.05 * b, 0.01 * c, 2e-3 * d, 2e-3 * e)
            p = jnp.asarray((_field() - C) / F)
            tol = 1e-12
        else:
            m = IntensifierDistortion([500 + 20 * a, 500 + 20 * b], 500.0,
                                      [0.08 * c, 0.01 * d], [0.04 * e, 0.01 * a],
                                      [2e-3 * b, 2e-3 * c])
            p = jnp.asarray(_field((1000, 1000), 25))
            tol = 1e-9
        np.testing.assert_allclose(np.asarray(_round_trip(m, p)), np.asarray(p), atol=tol,
                                   rtol=0)

    check()
