r"""`sample_posterior`: an emcee posterior of one frame's pose (optionally with the geometry).

The Laplace covariance of [`PoseFit`][diffpose.PoseFit] is the curvature of the likelihood at
its peak; this module samples the whole posterior instead, to check that approximation where it
may fail (few beads, large centroid noise, a prior from a smoothed track, uncertain calibration):

$$\log p(y,\theta \mid m) = -\frac{1}{2\sigma^2}\sum_i w_i\,
  \|\pi_\theta(P\,b_i) - m_i\|^2 + \log p(P) - \tfrac12\,\phi(\theta)^\top\Sigma_\theta^{-1}
  \phi(\theta) + \text{const.},\qquad P = M(\theta)\circ\hat P.\mathrm{retract}(y)$$

- `y (6,)`: the tangent of `Pose.retract` about the fitted pose `P̂` (a world-frame rotation
  vector about the body origin, radians, then the translation, mm): the coordinates of
  `PoseFit.covariance` and `crlb`, so posterior and Laplace covariances are directly comparable.
- `θ (p,)` (optional): geometry increments in the parametrisation of
  `diffpose.calibrate._single_view` (source mm, detector rotation about the focal spot rad,
  principal point px, SID mm) about `geometry`, with the calibration covariance as a Gaussian
  prior (`Calibration` or `GeometryPrior`). `M(θ)` is the rigid motion that takes the given
  camera to the trial one (identity without θ): the pose rides on the camera, as in
  `refine_jointly`, so the gauge parameters drop out of the likelihood (see
  `_Model.residuals`).
- `p(y)`: flat, or Gaussian in the tangent of a prior mean pose (`PosePrior`, e.g. from a
  smoothed track).

The log-probability (`_logprob.py`) is one jit-compiled, vectorised JAX function over the
walkers (`vectorize=True`). emcee calls it about twice per step on half the ensemble, so its cost
is per-call dispatch, not arithmetic: each batch size is compiled ahead of time with the frame's
data (body, pixels, geometry, priors) as one traced argument, once per shape and process, and
is called with NumPy arrays. The mode search (`solve_pose`) and the Laplace step are jitted per
shape too, so a second frame with the same beads and walkers compiles nothing.
"""

from __future__ import annotations

import math
import numbers
import time
import warnings
from typing import cast

import emcee
import jax.numpy as jnp
import numpy as np

from ..calibrate import BASE_NAMES, Reference
from ..estimate import PoseFit, Status, check_positive_scalar, solve_pose, to_detector_frame
from ..geometry import Pose, RigidBody, XrayGeometry
from ._logprob import _laplace_information, _LogProb, _Model, _world_jacobian, _world_tangents
from ._moves import LaplaceMove as LaplaceMove
from ._posterior_result import CHAIN_TAU_FACTOR as CHAIN_TAU_FACTOR
from ._posterior_result import PosePrior as PosePrior
from ._posterior_result import Posterior as Posterior
from ._posterior_result import ShortChainWarning as ShortChainWarning


# --- input checks -------------------------------------------------------------------------------
def _check_int(value, name, lo):
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < lo:
        raise ValueError(f"sample_posterior: {name} must be an integer >= {lo}; got {value!r}.")
    return int(value)


def _pose_prior(prior, dtype):
    if prior is None or (isinstance(prior, str) and prior == "flat"):
        return None, None
    if isinstance(prior, PoseFit):
        prior = PosePrior.from_fit(prior)
    if not isinstance(prior, PosePrior):
        raise TypeError(f"sample_posterior: prior must be None / 'flat', a PosePrior or an "
                        f"unbatched PoseFit; got {type(prior).__name__}.")
    if prior.mean.batch_shape != ():
        raise ValueError("sample_posterior: prior.mean must be an unbatched Pose.")
    cov = np.asarray(prior.covariance, np.float64)
    if cov.shape != (6, 6) or not np.all(np.isfinite(cov)):
        raise ValueError(f"sample_posterior: prior.covariance must be a finite (6, 6) matrix; got "
                         f"shape {cov.shape}.")
    if not (np.all(np.isfinite(np.asarray(prior.mean.translation_mm)))
            and np.all(np.isfinite(np.asarray(prior.mean.quaternion_wxyz)))):
        raise ValueError("sample_posterior: prior.mean contains NaN (a frame without a pose?).")
    try:
        low = np.linalg.cholesky(0.5 * (cov + cov.T))
    except np.linalg.LinAlgError:
        raise ValueError("sample_posterior: prior.covariance is not positive definite.") from None
    mean = Pose(prior.mean.quaternion_wxyz.astype(dtype), prior.mean.translation_mm.astype(dtype))
    return mean, jnp.asarray(np.linalg.inv(low), dtype)


def _calibration_prior(calibration, geometry, free, dtype):
    if calibration is None:
        if free is not None:
            raise ValueError("sample_posterior: calibration_free needs calibration=.")
        return None, None, ()
    from ._propagation import _calibration

    # the same parameter selection as the propagation functions (groups, names, submatrix)
    try:
        index, sub = _calibration(calibration, free)
    except (TypeError, ValueError) as err:
        raise type(err)(f"sample_posterior: {err}") from None
    try:
        low = np.linalg.cholesky(sub)
    except np.linalg.LinAlgError:
        raise ValueError("sample_posterior: the calibration covariance of the sampled parameters "
                         "is not positive definite.") from None
    if np.sign(np.linalg.det(np.asarray(geometry.detector_frame()))) != np.sign(np.linalg.det(
            np.asarray(calibration.geometry.detector_frame()))):
        raise ValueError("sample_posterior: geometry and calibration.geometry differ in "
                         "handedness.")
    return (Reference.from_geometry(calibration.geometry, dtype),
            jnp.asarray(np.linalg.inv(low), dtype), index)


def sample_posterior(body: RigidBody, pixels, geometry: XrayGeometry, *, sigma_px,
                     nwalkers: int = 32, nsteps: int = 2000, seed: int = 0, mask=None,
                     init: Pose | None = None, prior=None, calibration=None,
                     calibration_free=None, burn: int | None = None, thin: int | None = None,
                     initial_state=None, moves=None, progress: bool = False) -> Posterior:
    """Sample the posterior of one frame's pose with emcee's affine-invariant ensemble sampler.

    Arguments:
        body: the `RigidBody` (markers in its frame, mm).
        pixels: `(n, 2)` measured centroids `(u, v)`, pixels (top-left pixel centre at (0, 0));
            NaN = not visible.
        geometry: the `XrayGeometry` (with `calibration`, the mean of its prior: pass
            `calibration.geometry`).
        sigma_px: the centroid noise SD per image axis, pixels (positive; e.g. a sequence's
            `PoseFit.sigma_px`). The likelihood is Gaussian, isotropic, independent per marker.
        nwalkers, nsteps: ensemble size (at least `2 × dim`, emcee's requirement; dim = 6, plus
            the calibration parameters) and number of steps.
        seed: seeds the walkers' start and emcee's random state (results are reproducible).
        mask: optional `(n,)` bool, False = not visible.
        init: optional starting pose for the mode search (`solve_pose(init=...)`).
        prior: `None` / `"flat"` (flat in the tangent coordinates), or a `PosePrior` / an
            unbatched `PoseFit` (e.g. one frame of `solve_smoothed`): Gaussian in the tangent at
            its mean.
        calibration: a `Calibration` or `GeometryPrior`: the geometry parameters of
            `calibrate/_single_view.py` are sampled too, with its covariance as a Gaussian prior.
        calibration_free: the parameter groups sampled (`"source"`, `"rotation"`,
            `"principal_point"`, `"sid"`; default all four).
        burn, thin: steps dropped at the start and the thinning stride; default
            `ceil(3 τ_max)` (at most half the chain) and `max(1, floor(τ_max / 2))`.
        initial_state: optional `(nwalkers, dim)` start, in the sampler's coordinates: the
            tangent about the fitted pose (with a calibration: of the pose riding on the camera,
            see `_Model.world_pose`), then the geometry increments; default: a draw from the
            Laplace approximation at the fit.
        moves: emcee moves; default: half the steps emcee's `StretchMove`, half a
            `LaplaceMove` (independence proposals from the Laplace approximation, which cuts the
            autocorrelation time about tenfold where the posterior is near-Gaussian);
            `"stretch"` for emcee's default alone.
        progress: emcee's progress bar.

    Returns:
        A [`Posterior`][diffpose.Posterior] whose `samples` are in
        `PoseFit.covariance` coordinates about the fitted pose.

    Raises:
        ValueError: non-positive `sigma_px`, too few walkers, a frame whose pose cannot be
            solved (too few or collinear markers, not converged: the start is degenerate), an
            `initial_state` whose walkers are not linearly independent or have zero posterior
            density. Warns `ShortChainWarning` when `nsteps < 50 τ_max`.
    """
    sigma = check_positive_scalar(sigma_px, "sigma_px", allow_none=False)
    if not isinstance(body, RigidBody):
        raise TypeError(f"sample_posterior: body must be a RigidBody; got {type(body).__name__}.")
    if not isinstance(geometry, XrayGeometry):
        raise TypeError("sample_posterior: geometry must be an XrayGeometry.")
    px = np.asarray(pixels, np.float64)
    if px.shape != (body.num_markers, 2):
        raise ValueError(f"sample_posterior: pixels must have shape ({body.num_markers}, 2); got "
                         f"{px.shape}.")
    nsteps = _check_int(nsteps, "nsteps", 2)
    seed = _check_int(seed, "seed", 0)
    nwalkers = _check_int(nwalkers, "nwalkers", 1)
    dtype = jnp.float64
    prior_mean, prior_whiten = _pose_prior(prior, dtype)
    calib_mean, calib_whiten, index = _calibration_prior(calibration, geometry, calibration_free,
                                                         dtype)
    dim = 6 + len(index)
    if nwalkers < 2 * dim:
        raise ValueError(f"sample_posterior: nwalkers = {nwalkers} is too few for {dim} "
                         f"parameters; emcee's ensemble needs at least 2 x dim = {2 * dim}.")
    for name, v in (("burn", burn), ("thin", thin)):
        if v is not None:
            _check_int(v, name, 0 if name == "burn" else 1)
    if burn is not None and burn >= nsteps:
        raise ValueError(f"sample_posterior: burn = {burn} leaves no samples of {nsteps} steps.")

    t0 = time.perf_counter()
    fit = solve_pose(body, px, geometry, mask=mask, init=init, sigma_px=sigma)
    status = int(fit.status)
    if status not in (Status.OK, Status.HIGH_RESIDUAL, Status.AMBIGUOUS):
        code = Status(status)
        raise ValueError(f"sample_posterior: no starting pose for this frame ({code.name}: "
                         f"{code.message}); the posterior cannot be sampled from a degenerate "
                         "start.")
    visible = np.all(np.isfinite(px), axis=-1)
    if mask is not None:
        visible &= np.asarray(mask, bool)
    model = _Model(
        base=Pose(fit.pose.quaternion_wxyz.astype(dtype), fit.pose.translation_mm.astype(dtype)),
        markers=jnp.asarray(body.markers_mm, dtype),
        pixels=jnp.asarray(np.where(visible[:, None], px, 0.0), dtype),
        weights=jnp.asarray(visible, dtype), inv_var=jnp.asarray(1.0 / sigma**2, dtype),
        ref=Reference.from_geometry(geometry, dtype), prior_mean=prior_mean,
        prior_whiten=prior_whiten, calib_mean=calib_mean, calib_whiten=calib_whiten,
        calib_index=index)
    info = np.asarray(_laplace_information(model, dim), np.float64)
    try:
        low = np.linalg.cholesky(0.5 * (info + info.T))
        laplace = np.linalg.inv(info)
        laplace = 0.5 * (laplace + laplace.T)
    except np.linalg.LinAlgError:
        raise ValueError("sample_posterior: the information matrix at the fitted pose is singular "
                         "(the markers do not determine the pose): degenerate start.") from None
    log_prob = _LogProb(model, dim)
    if index:
        g_world = np.asarray(_world_jacobian(model, dim))
        laplace_pose = g_world @ laplace @ g_world.T
    else:
        laplace_pose = laplace

    rng = np.random.default_rng(seed)
    if initial_state is None:
        z = rng.standard_normal((nwalkers, dim))
        # ~ N(0, info⁻¹); C order: emcee keeps the start's memory layout for its coordinates
        start = np.ascontiguousarray(np.linalg.solve(low.T, z.T).T)
    else:
        start = np.ascontiguousarray(initial_state, np.float64)
        if start.shape != (nwalkers, dim):
            raise ValueError(f"sample_posterior: initial_state must have shape ({nwalkers}, "
                             f"{dim}); got {start.shape}.")
        if not emcee.ensemble.walkers_independent(start.copy()):
            raise ValueError("sample_posterior: the walkers of initial_state are not linearly "
                             "independent (a degenerate start: identical walkers, or all in a "
                             "lower-dimensional subspace); scatter them in every parameter.")
    lp0 = log_prob(start)
    if not np.all(np.isfinite(lp0)):
        raise ValueError(f"sample_posterior: {int(np.sum(~np.isfinite(lp0)))} walker(s) start "
                         "where the posterior density is zero (markers behind the source, or a "
                         "rotation increment beyond the tangent chart).")

    if moves is None:
        moves = [(emcee.moves.StretchMove(), 0.5), (LaplaceMove(laplace), 0.5)]
    elif isinstance(moves, str) and moves == "stretch":
        moves = None
    sampler = emcee.EnsembleSampler(nwalkers, dim, log_prob, vectorize=True, moves=moves)
    sampler.random_state = np.random.RandomState(seed).get_state()
    # the red/blue moves evaluate half-ensembles: compile those sizes before the timed run
    for size in {nwalkers // 2, nwalkers - nwalkers // 2}:
        log_prob.compile(size)
    t_setup = time.perf_counter() - t0
    t0 = time.perf_counter()
    sampler.run_mcmc(emcee.State(start, log_prob=lp0), nsteps, progress=progress)
    t_sampling = time.perf_counter() - t0
    # emcee's get_value is unannotated; its inferred None is for absent blobs only
    chain = cast(np.ndarray, sampler.get_chain())
    tau = np.asarray(emcee.autocorr.integrated_time(chain, c=5, tol=0, quiet=True), np.float64)
    tau_max = float(np.max(tau))
    reliable = bool(nsteps >= CHAIN_TAU_FACTOR * tau_max)
    if not reliable:
        warnings.warn(f"sample_posterior: the chain ({nsteps} steps) is shorter than "
                      f"{CHAIN_TAU_FACTOR} integrated autocorrelation times (tau_max = "
                      f"{tau_max:.1f} steps); raise nsteps to at least "
                      f"{int(math.ceil(CHAIN_TAU_FACTOR * tau_max))}.", ShortChainWarning,
                      stacklevel=2)
    if burn is None:
        burn = min(int(math.ceil(3.0 * tau_max)), nsteps // 2)
    if thin is None:
        thin = max(1, int(tau_max // 2))
    flat = cast(np.ndarray, sampler.get_chain(discard=burn, thin=thin, flat=True))
    if index:
        # the world tangents of the whole chain, a shape fixed by (nsteps, nwalkers), then emcee's
        # discard/thin selection: the kept count depends on τ, and would recompile per frame
        world = np.asarray(_world_tangents(model, chain.reshape(-1, dim))).reshape(
            chain.shape[:2] + (6,))
        pose_samples = world[burn + thin - 1::thin].reshape(-1, 6)
    else:
        pose_samples = flat[:, :6]
    flat_lp = cast(np.ndarray, sampler.get_log_prob(discard=burn, thin=thin, flat=True))
    return Posterior(
        reference=model.base, samples=pose_samples, log_prob=flat_lp,
        laplace_covariance=0.5 * (laplace_pose + laplace_pose.T),
        autocorr_time=tau, acceptance_fraction=np.asarray(sampler.acceptance_fraction),
        calibration_samples=flat[:, 6:] if index else None, burn=int(burn), thin=int(thin),
        num_steps=nsteps, num_walkers=nwalkers, reliable=reliable,
        calibration_names=tuple(BASE_NAMES[i] for i in index), setup_s=float(t_setup),
        sampling_s=float(t_sampling))


def check_laplace(fit: PoseFit, body: RigidBody, pixels, geometry: XrayGeometry, frames, *,
                  mask=None, **kwargs) -> np.ndarray:
    """emcee's check of a sequence's Laplace covariances on chosen frames.

    For each frame index in `frames`, samples the frame's posterior (`sample_posterior` with
    the fit's `sigma_px`, and `kwargs`) and returns the ratio of the posterior SD to the
    `PoseFit.covariance` SD per DOF on the detector axes, `(len(frames), 6)` in
    `DETECTOR_DOF_NAMES` order (rot_u, rot_v, rot_out, t_u, t_v, t_out). Ratios near 1 mean
    that the Laplace covariance describes the posterior; frames flagged `NONLINEAR` by
    `check_linearisation` are the ones worth checking. `pixels (T, n, 2)` and `mask (T, n)`
    are those the fit was made from.
    """
    if not isinstance(fit, PoseFit) or len(fit.pose.batch_shape) != 1:
        raise TypeError("check_laplace: fit must be a PoseFit over frames (batch shape (T,)).")
    px = np.asarray(pixels, np.float64)
    num = fit.pose.batch_shape[0]
    if px.shape[:1] != (num,):
        raise ValueError(f"check_laplace: pixels must have {num} frames; got {px.shape}.")
    idx = [int(t) for t in np.atleast_1d(frames)]
    if not idx or any(t < -num or t >= num for t in idx):
        raise ValueError(f"check_laplace: frames must be indices into {num} frames.")
    out = np.full((len(idx), 6), np.nan)
    for k, t in enumerate(idx):
        m = None if mask is None else np.asarray(mask)[t]
        post = sample_posterior(body, px[t], geometry, sigma_px=float(fit.sigma_px), mask=m,
                                init=fit.pose[t], **kwargs)
        lap = np.sqrt(np.diag(np.asarray(to_detector_frame(fit.covariance[t], geometry))))
        out[k] = np.sqrt(np.diag(post.covariance_detector(geometry))) / lap
    return out
