"""The result types of `sample_posterior`: `Posterior` (samples and emcee's diagnostics),
`PosePrior` (a Gaussian prior on one frame's pose) and `ShortChainWarning`."""

from __future__ import annotations

import numbers

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..estimate import PoseFit, to_detector_frame
from ..geometry import Pose, XrayGeometry

CHAIN_TAU_FACTOR = 50
"""emcee's rule of thumb: trust `τ` (and the chain) when it is longer than 50 τ."""


class ShortChainWarning(UserWarning):
    """The chain is shorter than 50 integrated autocorrelation times: its `τ` estimate, and the
    Monte Carlo error of the posterior summaries, are unreliable; run more steps."""


class PosePrior(eqx.Module):
    """A Gaussian prior on one frame's pose: `mean` (`Pose`, unbatched) and `covariance (6,6)`
    over the tangent of `Pose.retract` at the mean (rotation vector rad, translation mm), the
    parametrisation of `PoseFit.covariance`.

    `PosePrior.from_fit(fit, t)` takes frame `t` of a fit, e.g. of `solve_smoothed`. A smoothed
    track that used this frame's pixels already contains their information: prior and
    likelihood then count it twice (the posterior is too narrow by up to √2); smooth the
    sequence without the frame for an honest prior.
    """

    mean: Pose
    covariance: jnp.ndarray

    @classmethod
    def from_fit(cls, fit: PoseFit, index=None) -> PosePrior:
        if not isinstance(fit, PoseFit):
            raise TypeError(f"PosePrior.from_fit: fit must be a PoseFit; got "
                            f"{type(fit).__name__}.")
        f = fit if index is None else fit[index]
        if f.pose.batch_shape != ():
            raise ValueError("PosePrior.from_fit: pass the frame index of a batched PoseFit.")
        return cls(f.pose, f.covariance)


class Posterior(eqx.Module):
    """Samples of one frame's pose posterior, with emcee's diagnostics.

    - `reference`: the fitted pose (`Pose`) the tangent coordinates are taken about.
    - `samples (S, 6)`: tangent `(rotvec rad, translation_mm)` of every kept sample about
      `reference` (`reference.retract(samples[k])` is the pose), in `PoseFit.covariance` order,
      after burn-in and thinning, all walkers pooled.
    - `calibration_samples (S, p)` / `calibration_names`: the geometry increments (about the
      given geometry, `_single_view.py` names and units) when the calibration was sampled, else
      `None` / `()`.
    - `log_prob (S,)`: the log-posterior (up to a constant) of every kept sample.
    - `laplace_covariance (6, 6)`: the Gaussian (Laplace) approximation of the pose at the fit,
      same coordinates as `samples` (`σ² (JᵀJ)⁻¹` with the priors' information added and,
      with a calibration, the geometry's uncertainty carried into the world pose): what
      `PoseFit.covariance` claims, for comparison with `covariance`.
    - `autocorr_time (d,)`: integrated autocorrelation time per parameter, steps (emcee's
      estimator, `c = 5`); `acceptance_fraction (nwalkers,)`.
    - `burn`, `thin`, `num_steps`, `num_walkers`: the chain's bookkeeping.
    - `reliable`: `num_steps ≥ 50 · max τ` (otherwise a `ShortChainWarning` was issued).
    - `setup_s`, `sampling_s`: wall time of the set-up (mode search, Laplace approximation,
      and on the first call of a shape compiling the log-probability) and of emcee's run,
      seconds.
    """

    reference: Pose
    samples: np.ndarray
    log_prob: np.ndarray
    laplace_covariance: np.ndarray
    autocorr_time: np.ndarray
    acceptance_fraction: np.ndarray
    calibration_samples: np.ndarray | None
    burn: int = eqx.field(static=True)
    thin: int = eqx.field(static=True)
    num_steps: int = eqx.field(static=True)
    num_walkers: int = eqx.field(static=True)
    reliable: bool = eqx.field(static=True)
    calibration_names: tuple[str, ...] = eqx.field(static=True, default=())
    setup_s: float = eqx.field(static=True, default=float("nan"))
    sampling_s: float = eqx.field(static=True, default=float("nan"))

    @property
    def mean(self) -> np.ndarray:
        """Posterior mean `(6,)` of the pose tangent about `reference`."""
        return np.mean(self.samples, axis=0)

    @property
    def covariance(self) -> np.ndarray:
        """Posterior covariance `(6, 6)` of the pose tangent (world axes)."""
        return np.cov(self.samples, rowvar=False)

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.diag(self.covariance))

    @property
    def mean_pose(self) -> Pose:
        """`reference.retract(mean)`."""
        return self.reference.retract(jnp.asarray(self.mean))

    def poses(self) -> Pose:
        """All kept samples as a batched `Pose (S,)`."""
        return self.reference.retract(jnp.asarray(self.samples))

    def credible_interval(self, q: float = 0.95) -> np.ndarray:
        """Equal-tailed central credible intervals `(2, 6)` (lower row, upper row) holding
        probability `q` of each tangent coordinate's marginal (world axes)."""
        return _quantiles(self.samples, q)

    def samples_detector(self, geometry: XrayGeometry) -> np.ndarray:
        """`samples` on the detector axes `(S, 6)`: rotation about (u, v, out-of-plane), then
        translation along (in-plane u, in-plane v, out-of-plane), as `PoseFit.std_detector`."""
        f = np.asarray(geometry.detector_frame(), np.float64)
        return np.concatenate([self.samples[:, :3] @ f.T, self.samples[:, 3:] @ f.T], axis=1)

    def covariance_detector(self, geometry: XrayGeometry) -> np.ndarray:
        return np.asarray(to_detector_frame(self.covariance, geometry))

    def std_detector(self, geometry: XrayGeometry) -> dict[str, float]:
        """Posterior SDs on the detector axes (rad, mm), keyed like `PoseFit.std_detector`."""
        from ..estimate import DETECTOR_DOF_NAMES

        sd = np.sqrt(np.diag(self.covariance_detector(geometry)))
        return {n: float(sd[i]) for i, n in enumerate(DETECTOR_DOF_NAMES)}

    def credible_interval_detector(self, geometry: XrayGeometry, q: float = 0.95) -> np.ndarray:
        """`credible_interval` of `samples_detector(geometry)`, `(2, 6)`."""
        return _quantiles(self.samples_detector(geometry), q)


def _quantiles(samples, q) -> np.ndarray:
    if isinstance(q, bool) or not isinstance(q, numbers.Real) or not 0.0 < float(q) < 1.0:
        raise ValueError(f"credible_interval: q must be a probability in (0, 1); got {q!r}.")
    a = 0.5 * (1.0 - float(q))
    return np.quantile(samples, [a, 1.0 - a], axis=0)

