import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import diffpose as dp
from diffpose.geometry import so3 as _so3

rotvecs = st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3).map(np.array)
vecs = st.lists(st.floats(-500.0, 500.0), min_size=3, max_size=3).map(np.array)


def test_rotvec_matches_scipy():
    rng = np.random.default_rng(0)
    w = rng.uniform(-3, 3, (50, 3))
    w = w[np.linalg.norm(w, axis=1) < np.pi - 1e-3]
    np.testing.assert_allclose(_so3.matrix_from_rotvec(w), Rotation.from_rotvec(w).as_matrix(),
                               atol=1e-12)
    np.testing.assert_allclose(_so3.rotvec_from_matrix(Rotation.from_rotvec(w).as_matrix()), w,
                               atol=1e-10)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-7, 1e-3, 1.0, np.pi - 1e-6, np.pi])
def test_log_exp_round_trip_and_finite_gradients(angle):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    w = jnp.asarray(axis * angle)
    m = _so3.matrix_from_rotvec(w)
    back = _so3.rotvec_from_matrix(m)
    if angle < np.pi - 1e-3:
        np.testing.assert_allclose(back, w, atol=1e-9)
    else:  # at π the axis sign is arbitrary; the rotation must match
        np.testing.assert_allclose(_so3.matrix_from_rotvec(back), m, atol=1e-9)
    jac_exp = jax.jacfwd(_so3.matrix_from_rotvec)(w)
    jac_log = jax.jacfwd(_so3.rotvec_from_matrix)(m)
    jac_rev = jax.jacrev(_so3.rotvec_from_matrix)(m)
    assert np.all(np.isfinite(jac_exp)) and np.all(np.isfinite(jac_log))
    assert np.all(np.isfinite(jac_rev))


def test_exp_jacobian_at_identity_is_skew():
    jac = jax.jacfwd(_so3.matrix_from_rotvec)(jnp.zeros(3))
    # d R / d w_k at 0 = [e_k]x
    for k in range(3):
        np.testing.assert_allclose(jac[..., k], _so3.skew(jnp.eye(3)[k]), atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(rotvecs, vecs, rotvecs, vecs)
def test_group_laws(w1, t1, w2, t2):
    a = dp.Pose.from_rotvec(w1, t1)
    b = dp.Pose.from_rotvec(w2, t2)
    ident = a.inverse().compose(a)
    np.testing.assert_allclose(ident.rotation_matrix(), np.eye(3), atol=1e-9)
    np.testing.assert_allclose(ident.translation_mm, 0.0, atol=1e-7)
    np.testing.assert_allclose(a.compose(b).as_matrix(), a.as_matrix() @ b.as_matrix(),
                               atol=1e-8)
    np.testing.assert_allclose(a.retract(a.local(b)).as_matrix(), b.as_matrix(), atol=1e-7)
    p = np.array([1.0, -2.0, 3.0])
    np.testing.assert_allclose(a.compose(b).apply(p), a.apply(b.apply(p)), atol=1e-8)


def test_matrix_round_trip_and_batches():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(5, 7, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    pose = dp.Pose(q, rng.normal(size=(5, 7, 3)))
    assert pose.batch_shape == (5, 7)
    back = dp.Pose.from_matrix(pose.as_matrix())
    np.testing.assert_allclose(back.as_matrix(), pose.as_matrix(), atol=1e-12)
    markers = rng.normal(size=(4, 3))
    out = pose.apply(markers)  # shared markers
    assert out.shape == (5, 7, 4, 3)
    np.testing.assert_allclose(out[2, 3], pose[2, 3].apply(markers), atol=1e-12)
    per_pose = pose.apply(rng.normal(size=(5, 7, 3)))
    assert per_pose.shape == (5, 7, 3)
    assert pose.rotvec.shape == (5, 7, 3)


def test_pose_bad_input():
    with pytest.raises(ValueError, match="batch shape"):
        dp.Pose(np.zeros((2, 4)), np.zeros((3, 3)))
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match="not a proper rotation"):
        dp.Pose.from_matrix(bad)
    refl = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="not a proper rotation"):
        dp.Pose.from_matrix(refl)
    with pytest.raises(ValueError, match="NaN"):
        dp.Pose.from_matrix(np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match=r"\(\.\.\.,4,4\)"):
        dp.Pose.from_matrix(np.eye(3))
    with pytest.raises(ValueError, match="do not match"):
        dp.Pose.identity((4,)).apply(np.zeros((5, 2, 3)))


def test_pose_jit_vmap():
    rng = np.random.default_rng(3)
    w, t = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    f = lambda w, t: dp.Pose.from_rotvec(w, t).compose(dp.Pose.from_rotvec(t * 0.01, w)).rotvec  # noqa
    np.testing.assert_allclose(jax.jit(f)(w, t), f(w, t), atol=1e-12)
    np.testing.assert_allclose(jax.vmap(f)(w, t), np.stack([f(a, b) for a, b in zip(w, t)]),
                               atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 1e-7, 0.3, 2.5])
def test_so3_left_jacobian_against_finite_differences(angle):
    """`so3.left_jacobian_apply` (used by the solvers to map tangent perturbations) against
    the definition `exp(φ + ε) = exp(J_l(φ) ε) exp(φ)`, by central differences, at and near
    zero angle (its Taylor branch) and far from it."""
    axis = np.array([0.3, -0.8, 0.52]) / np.linalg.norm([0.3, -0.8, 0.52])
    phi = jnp.asarray(angle * axis)
    r0 = np.asarray(_so3.matrix_from_rotvec(phi))
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        plus = np.asarray(_so3.matrix_from_rotvec(phi + e)) @ r0.T
        minus = np.asarray(_so3.matrix_from_rotvec(phi - e)) @ r0.T
        # the rotation vector of exp(phi ± e) exp(phi)^T, to first order ± J_l e
        d = (np.asarray(_so3.rotvec_from_matrix(plus)) -
             np.asarray(_so3.rotvec_from_matrix(minus))) / (2 * h)
        np.testing.assert_allclose(np.asarray(_so3.left_jacobian_apply(phi, jnp.eye(3)[k])),
                                   d, atol=1e-7)


def test_so3_component_forms_equal_array_forms():
    """The component ("entries") forms the solvers' and the posterior's kernels use are the
    array forms' values, also in the Taylor branches (tiny angles) and for q and -q."""
    rng = np.random.default_rng(5)
    v = np.concatenate([rng.normal(size=(20, 3)), 1e-7 * rng.normal(size=(5, 3))])
    q = np.asarray(_so3.quat_from_rotvec(v))
    q_e = np.stack(_so3.quat_from_rotvec_entries(v[:, 0], v[:, 1], v[:, 2]), -1)
    np.testing.assert_allclose(q_e, q, rtol=0, atol=1e-15)
    for sign in (1.0, -1.0):
        r_e = np.stack(_so3.rotvec_from_quat_entries(tuple(sign * q[:, k] for k in range(4))),
                       -1)
        np.testing.assert_allclose(r_e, v, rtol=1e-12, atol=1e-15)
    m_e = np.array([[np.asarray(x) for x in row] for row in _so3.rotation_entries(q.T)])
    np.testing.assert_allclose(np.moveaxis(m_e, -1, 0), Rotation.from_rotvec(v).as_matrix(),
                               atol=1e-14)
    ab = np.stack(_so3.quat_multiply_entries(tuple(q[:, k] for k in range(4)),
                                             tuple(q[::-1, k] for k in range(4))), -1)
    np.testing.assert_allclose(ab, np.asarray(_so3.quat_multiply(q, q[::-1])), atol=1e-15)
