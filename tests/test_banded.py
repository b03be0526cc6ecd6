"""The block-banded solver of `solve_smoothed` (`estimate/_banded.py`) against dense linear
algebra: least-squares solves and marginal covariances for random block-pentadiagonal
problems (both operator kinds the solver accepts: the residual Jacobian and the square
Hessian of optimistix' implicit adjoint), on the real linearisation of `solve_smoothed`'s
residuals, and the gradient of a least-squares solution through the implicit adjoint."""

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import pytest

import diffpose as dp
from diffpose.estimate import Camera, _banded, _smooth_residuals

F64 = jnp.float64


def _random_band_problem(rng, num, rows):
    """Blocks of a random J with the sequence structure: per-frame rows `(T, m, 6)` and prior
    rows `(T-2, 3, 6, 6)` (prior residual k touches frames k, k+1, k+2)."""
    frames = rng.normal(size=(num, rows, 6))
    prior = rng.normal(size=(num - 2, 3, 6, 6))
    return frames, prior


def _jacobian_operator(frames, prior):
    frames, prior = jnp.asarray(frames), jnp.asarray(prior)
    num = frames.shape[0]

    def mv(y):
        pr = sum(jnp.einsum("kri,ki->kr", prior[:, j], y[j:num - 2 + j]) for j in range(3))
        return {"frames": jnp.einsum("tmi,ti->tm", frames, y), "prior": pr}

    return lx.FunctionLinearOperator(mv, jax.ShapeDtypeStruct((num, 6), F64))


def _dense_jacobian(frames, prior):
    num, rows = frames.shape[:2]
    jf = np.zeros((num * rows, num * 6))
    for t in range(num):
        jf[t * rows:(t + 1) * rows, 6 * t:6 * t + 6] = frames[t]
    jp = np.zeros(((num - 2) * 6, num * 6))
    for k in range(num - 2):
        for j in range(3):
            jp[6 * k:6 * k + 6, 6 * (k + j):6 * (k + j) + 6] = prior[k, j]
    return np.concatenate([jf, jp])


@eqx.filter_jit
def _banded_all(op, vec, num):
    """State, solution, result and marginal covariances in one compiled call."""
    solver = _banded.BandedSequenceSolver(num)
    state = solver.init(op, {})
    x, result, _ = solver.compute(state, vec, {})
    return state, x, result, solver.marginal_covariances(state)


def _diagonal_blocks(mat, num):
    return np.stack([mat[6 * t:6 * t + 6, 6 * t:6 * t + 6] for t in range(num)])


# T = 6: two super-blocks with padding; 16: an exact multiple of SUPER
@pytest.mark.parametrize("num", [6, 16])
def test_least_squares_and_marginals_match_dense(num):
    rng = np.random.default_rng(num)
    frames, prior = _random_band_problem(rng, num, rows=4)  # 4 < 6 rows: only the prior
    op = _jacobian_operator(frames, prior)                  # makes JᵀJ invertible
    jac = _dense_jacobian(frames, prior)
    assert np.linalg.matrix_rank(jac[: num * 4]) < 6 * num  # the frames alone are singular
    vec = {"frames": jnp.asarray(rng.normal(size=(num, 4))),
           "prior": jnp.asarray(rng.normal(size=(num - 2, 6)))}
    state, x, result, cov = _banded_all(op, vec, num)
    # the 18 coloured JVPs recover every block exactly
    np.testing.assert_allclose(state.frames, frames, rtol=0, atol=1e-12)
    np.testing.assert_allclose(state.prior, prior, rtol=0, atol=1e-12)
    assert result == lx.RESULTS.successful
    dense_rhs = np.concatenate([np.ravel(vec["frames"]), np.ravel(vec["prior"])])
    expect = np.linalg.lstsq(jac, dense_rhs, rcond=None)[0].reshape(num, 6)
    np.testing.assert_allclose(x, expect, rtol=1e-9, atol=1e-11)

    normal_inv = np.linalg.inv(jac.T @ jac)
    assert cov.shape == (num, 6, 6)
    np.testing.assert_allclose(cov, _diagonal_blocks(normal_inv, num), rtol=1e-8,
                               atol=1e-12 * np.abs(normal_inv).max())

    # and through lineax' own entry point
    sol = eqx.filter_jit(lx.linear_solve)(op, vec, _banded.BandedSequenceSolver(num))
    np.testing.assert_allclose(sol.value, expect, rtol=1e-9, atol=1e-11)

    # several right-hand sides in parameter space at once (the smoother's noise probes)
    rhs = rng.normal(size=(3, num, 6))
    many = _banded.BandedSequenceSolver(num).solve_normal_many(state, jnp.asarray(rhs))
    want = np.einsum("ij,kj->ki", normal_inv, rhs.reshape(3, -1)).reshape(3, num, 6)
    np.testing.assert_allclose(many, want, rtol=1e-8, atol=1e-10 * np.abs(want).max())


@pytest.mark.parametrize("num", [7])
def test_square_spd_operator_matches_dense(num):
    """The symmetric operator of the implicit adjoint: a random SPD block-pentadiagonal
    matrix given only as a matrix-vector product (band recovered from 30 probes)."""
    rng = np.random.default_rng(100 + num)
    frames, prior = _random_band_problem(rng, num, rows=3)
    jac = _dense_jacobian(frames, prior)
    mat = jac.T @ jac + 0.1 * np.eye(6 * num)
    # a general SPD block-pentadiagonal matrix, not only JᵀJ: add a symmetric banded part
    # that keeps it positive definite
    sym = np.zeros_like(mat)
    for t in range(num):
        for off in (0, 1, 2):
            if t + off < num:
                blk = 0.05 * rng.normal(size=(6, 6))
                sym[6 * t:6 * t + 6, 6 * (t + off):6 * (t + off) + 6] += blk
    sym = sym + sym.T
    mat = mat + sym + (abs(np.linalg.eigvalsh(sym).min()) + 0.01) * np.eye(6 * num)
    assert np.linalg.eigvalsh(mat).min() > 0
    band = np.abs(np.arange(6 * num)[:, None] // 6 - np.arange(6 * num)[None] // 6) > 2
    assert np.all(mat[band] == 0)
    a = jnp.asarray(mat)
    op = lx.FunctionLinearOperator(lambda y: (a @ y.reshape(-1)).reshape(num, 6),
                                   jax.ShapeDtypeStruct((num, 6), F64))
    rhs = rng.normal(size=(num, 6))
    state, x, result, cov = _banded_all(op, jnp.asarray(rhs), num)
    assert state.frames is None
    assert result == lx.RESULTS.successful
    np.testing.assert_allclose(x, np.linalg.solve(mat, rhs.reshape(-1)).reshape(num, 6),
                               rtol=1e-9, atol=1e-12)
    inv = np.linalg.inv(mat)
    np.testing.assert_allclose(cov, _diagonal_blocks(inv, num),
                               rtol=1e-8, atol=1e-12 * np.abs(inv).max())
    # symmetric: the transpose of the state is the state
    solver = _banded.BandedSequenceSolver(num)
    tstate, _ = solver.transpose(state, {})
    assert tstate is state


def test_indefinite_operator_reports_singular():
    num = 6
    mat = -np.eye(6 * num)
    a = jnp.asarray(mat)
    op = lx.FunctionLinearOperator(lambda y: (a @ y.reshape(-1)).reshape(num, 6),
                                   jax.ShapeDtypeStruct((num, 6), F64))
    _, x, result, _ = _banded_all(op, jnp.ones((num, 6)), num)
    assert result == lx.RESULTS.singular
    assert np.all(np.asarray(x) == 0)  # no NaN handed on


def _smooth_problem(body, geometry, num=13, seed=0):
    """Arguments of `solve_smoothed`'s residual function for a simulated smooth motion with
    uneven frame times, a hidden marker and a frame without markers."""
    rng = np.random.default_rng(seed)
    times = np.cumsum(rng.uniform(0.8, 1.2, num))
    centre = np.asarray(geometry.source_mm) + 700.0 * np.asarray(geometry.detector_normal)
    rot = np.outer(np.sin(0.3 * times), [0.2, -0.1, 0.3]) + 0.1
    trans = centre + np.outer(times, [1.0, -0.5, 2.0])
    truth = dp.Pose.from_rotvec(jnp.asarray(rot), jnp.asarray(trans))
    px = np.asarray(dp.project(geometry, truth.apply(body.markers_mm)))
    px = px + rng.normal(0, 0.3, px.shape)
    weights = np.ones(px.shape[:2])
    weights[3, 2] = 0.0
    weights[7] = 0.0  # a bridged frame: its pose comes from the prior alone
    base = truth.retract(jnp.asarray(rng.normal(0, 0.01, (num, 6))))
    frame = geometry.detector_frame().astype(F64)
    args = (base, body.markers_mm.astype(F64), jnp.asarray(px), jnp.asarray(weights),
            Camera.from_geometry(geometry, F64), jnp.asarray(1 / 0.3), jnp.asarray(times),
            frame, jnp.sqrt(jnp.asarray([1e-3, 2e-3, 5e-4, 0.3, 0.2, 0.5])), None, None,
            # the last two frames pad the sequence: pinned to their base, out of the prior
            jnp.asarray(np.arange(num) < num - 2))
    return args, num


def test_real_smoothed_linearisation(body, tilted_geometry):
    args, num = _smooth_problem(body, tilted_geometry)
    y = jnp.asarray(np.random.default_rng(1).normal(0, 1e-3, (num, 6)))
    fn = lambda v: _smooth_residuals._residuals(v, args)  # noqa: E731

    @jax.jit
    def banded_and_dense(v):
        r0, jvp = jax.linearize(fn, v)
        op = lx.FunctionLinearOperator(jvp, jax.ShapeDtypeStruct((num, 6), F64))
        solver = _banded.BandedSequenceSolver(num)
        state = solver.init(op, {})
        x, result, _ = solver.compute(state, r0, {})
        flat = lambda u: jnp.concatenate([t.ravel() for t in jax.tree.leaves(fn(u))])  # noqa: E731
        # the smoother's solver probes rotation and translation together (9 prior JVPs)
        sep = _banded.BandedSequenceSolver(num, separable=True).init(op, {})
        return (r0, state, x, result, solver.marginal_covariances(state), jax.jacfwd(flat)(v),
                sep)

    r0, state, x, result, cov, jac, sep = banded_and_dense(y)
    np.testing.assert_array_equal(sep.frames, state.frames)
    np.testing.assert_allclose(sep.prior, state.prior, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(sep.linv, state.linv, rtol=1e-9, atol=1e-12)
    # also under the robust prior (pseudo-Huber per acceleration component: still separable)
    robust = args[:10] + (jnp.full((6,), 0.5),) + args[11:]

    @jax.jit
    def both_bands(v):
        _, jvp = jax.linearize(lambda u: _smooth_residuals._residuals(u, robust), v)
        op = lx.FunctionLinearOperator(jvp, jax.ShapeDtypeStruct((num, 6), F64))
        return (_banded.band_from_jacobian(op, num, F64),
                _banded.band_from_jacobian(op, num, F64, separable=True))

    (f_full, p_full), (f_sep, p_sep) = both_bands(y)
    assert float(jnp.max(jnp.abs(p_full - state.prior))) > 1e-6  # the loss changed the rows
    np.testing.assert_array_equal(f_sep, f_full)
    np.testing.assert_allclose(p_sep, p_full, rtol=1e-12, atol=1e-15)
    assert list(r0) == ["frames", "prior"]  # the leaf order used for the dense J
    jac = np.asarray(jac).reshape(-1, num * 6)
    # the per-frame part of J is block-diagonal, the prior's part spans three frames
    rows = r0["frames"].shape[1]
    jf = jac[: num * rows].reshape(num, rows, num, 6)
    off_diag = ~np.eye(num, dtype=bool)
    assert np.all(jf[np.where(off_diag)[0], :, np.where(off_diag)[1]] == 0)
    assert np.all(jac[: num * rows].reshape(num, rows, num * 6)[7] == 0)  # no markers
    np.testing.assert_allclose(state.frames, np.stack([jf[t, :, t] for t in range(num)]),
                               rtol=1e-10, atol=1e-10)
    rhs = np.concatenate([np.ravel(r0["frames"]), np.ravel(r0["prior"])])
    assert result == lx.RESULTS.successful
    np.testing.assert_allclose(x, np.linalg.lstsq(jac, rhs, rcond=None)[0].reshape(num, 6),
                               rtol=1e-7, atol=1e-12)
    inv = np.linalg.inv(jac.T @ jac)
    cov = np.asarray(cov)
    np.testing.assert_allclose(cov, _diagonal_blocks(inv, num), rtol=1e-7,
                               atol=1e-10 * np.abs(inv).max())
    # the bridged frame is less certain than its neighbours in every coordinate
    sd = np.sqrt(np.diagonal(cov, axis1=1, axis2=2))
    assert np.all(sd[7] > sd[6]) and np.all(sd[7] > sd[8])


def _toy_residuals(y, args):
    """A nonlinear problem with the sequence's band structure (8 rows per frame)."""
    mats, obs, w = args
    z = y + 0.3 * jnp.sin(y)
    frames = jnp.einsum("tmi,ti->tm", mats, z) - obs
    prior = w * (y[:-2] - 2 * y[1:-1] + y[2:])
    return {"frames": frames, "prior": prior}


def _toy_solve(obs, mats, w, solver_lin):
    num = obs.shape[0]
    solver = optx.GaussNewton(rtol=1e-13, atol=1e-13, linear_solver=solver_lin)
    sol = optx.least_squares(_toy_residuals, solver, jnp.zeros((num, 6)), (mats, obs, w),
                             max_steps=100, adjoint=optx.ImplicitAdjoint(linear_solver=solver_lin))
    return sol.value


def test_implicit_adjoint_gradient_matches_finite_differences():
    num = 9
    rng = np.random.default_rng(7)
    mats = jnp.asarray(rng.normal(size=(num, 8, 6)))
    obs = jnp.asarray(rng.normal(size=(num, 8)))
    weight = jnp.asarray(rng.normal(size=(num, 6)))
    w = 2.0
    banded = _banded.BandedSequenceSolver(num)

    def loss(o, solver_lin):
        return jnp.sum(weight * _toy_solve(o, mats, w, solver_lin))

    dense = lx.AutoLinearSolver(well_posed=None)
    grad_fn = eqx.filter_jit(jax.grad(loss))
    grad = np.asarray(grad_fn(obs, banded))
    grad_dense = np.asarray(grad_fn(obs, dense))
    np.testing.assert_allclose(grad, grad_dense, rtol=1e-8, atol=1e-11)
    f = jax.jit(lambda o: loss(o, banded))
    eps = 1e-6
    fd = np.zeros(obs.shape)
    for t, m in [(0, 0), (2, 5), (4, 3), (8, 7), (6, 1)]:
        e = jnp.zeros(obs.shape).at[t, m].set(eps)
        fd[t, m] = (f(obs + e) - f(obs - e)) / (2 * eps)
        assert abs(grad[t, m]) > 1e-3
        np.testing.assert_allclose(grad[t, m], fd[t, m], rtol=1e-6)


def test_least_squares_transpose_is_refused():
    num = 5
    frames, prior = _random_band_problem(np.random.default_rng(0), num, rows=6)
    solver = _banded.BandedSequenceSolver(num)
    vec = {"frames": jnp.zeros((num, 6)), "prior": jnp.zeros((num - 2, 6))}
    state = _banded_all(_jacobian_operator(frames, prior), vec, num)[0]
    with pytest.raises(NotImplementedError):
        solver.transpose(state, {})


def test_long_sequence_is_linear_time():
    """10,000 frames: the band from 18 JVPs and the factorisation, no dense matrix."""
    num = 10_000
    rng = np.random.default_rng(3)
    frames, prior = _random_band_problem(rng, num, rows=4)
    op = _jacobian_operator(frames, prior)
    solver = _banded.BandedSequenceSolver(num)
    vec = {"frames": jnp.asarray(rng.normal(size=(num, 4))),
           "prior": jnp.asarray(rng.normal(size=(num - 2, 6)))}
    x = jax.jit(lambda v: solver.compute(solver.init(op, {}), v, {})[0])(vec)
    # the normal equations hold: Jᵀ(J x - b) = 0, evaluated blockwise
    def jt(v):
        g = jnp.einsum("tmi,tm->ti", frames, v["frames"])
        for j in range(3):
            g = g.at[j:num - 2 + j].add(jnp.einsum("kri,kr->ki", prior[:, j], v["prior"]))
        return np.asarray(g)

    r = op.mv(x)
    grad = jt({k: r[k] - vec[k] for k in r})
    assert np.abs(grad).max() < 1e-9 * np.abs(jt(vec)).max()


def test_unrolled_batched_products_equal_einsum():
    """`batched_gram` / `batched_transpose_apply` (the unrolled forms the banded solver uses
    because XLA's CPU backend runs batched small einsums 4-5x slower) are the contractions
    `tmi,tmj->tij` and `tmi,tm->ti`, for one and for several rows."""
    rng = np.random.default_rng(3)
    for rows in (1, 5, 12):
        a = jnp.asarray(rng.normal(size=(17, rows, 6)))
        b = jnp.asarray(rng.normal(size=(17, rows, 4)))
        v = jnp.asarray(rng.normal(size=(17, rows)))
        np.testing.assert_allclose(_banded.batched_gram(a, b),
                                   np.einsum("tmi,tmj->tij", a, b), rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(_banded.batched_transpose_apply(a, v),
                                   np.einsum("tmi,tm->ti", a, v), rtol=1e-13, atol=1e-13)


def test_unrolled_spd_inverse_and_solve_match_numpy():
    """The unrolled Cholesky of the per-frame solver (one factorisation shared by the six
    columns of the inverse, zeros of the unit vectors skipped) against NumPy, including an
    ill-conditioned matrix (condition ~1e10, as an out-of-plane direction gives)."""
    from diffpose.estimate import _camera

    rng = np.random.default_rng(4)
    q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    for spectrum in (np.linspace(1.0, 3.0, 6), np.logspace(0, 10, 6)):
        a = (q * spectrum) @ q.T
        a = 0.5 * (a + a.T)
        lists = [[jnp.asarray(a[i, j]) for j in range(6)] for i in range(6)]
        inv = np.asarray(_camera.spd_inverse_lists(lists))
        np.testing.assert_allclose(inv @ a, np.eye(6), atol=1e-6)
        np.testing.assert_allclose(inv, inv.T, rtol=0, atol=1e-12 * np.abs(inv).max())
        b = rng.normal(size=6)
        x = np.asarray(jnp.stack(_camera._cholesky_solve(lists, [jnp.asarray(v) for v in b])))
        np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-5,
                                   atol=1e-12 * np.abs(np.linalg.solve(a, b)).max())
