"""Validation statistics of measurement errors (thesis §3.2.4–3.2.5) and a time-lag check.

Host-side NumPy/SciPy: these summarise finished results and are never traced by JAX.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import cast

import numpy as np
from scipy import special, stats

__all__ = ["ErrorStatistics", "LagCheck", "check_lag", "error_statistics"]

# Monte Carlo size of the Lilliefors null distribution: p-values resolve to ~1/1000, enough to
# tell "normal" (thesis: p > 0.1) from "not normal" (p < 0.05).
_LILLIEFORS_DRAWS = 1000
# Beyond this many errors the null distribution of sqrt(n)·D is at its large-n limit; larger
# samples are scaled from it instead of simulated at full size.
_LILLIEFORS_MAX_N = 4000


def _as_float_array(x, name: str, fn: str) -> np.ndarray:
    if isinstance(x, (str, bytes)) or x is None:
        raise TypeError(f"{fn}: {name} must be an array of numbers; got {type(x).__name__}.")
    try:
        a = np.array(x, dtype=np.float64)  # a copy: read-only inputs are never written
    except (TypeError, ValueError):
        raise TypeError(f"{fn}: {name} must be an array of numbers; got "
                        f"{type(x).__name__}.") from None
    return a


def _check_level(level, fn: str) -> float:
    if isinstance(level, bool) or not isinstance(level, (int, float, np.floating)):
        raise TypeError(f"{fn}: level must be a number in (0, 1); got {type(level).__name__}.")
    level = float(level)
    if not 0.0 < level < 1.0:
        raise ValueError(f"{fn}: level must be in (0, 1), e.g. 0.95; got {level}.")
    return level


@functools.lru_cache(maxsize=16)
def _lilliefors_null(n: int) -> np.ndarray:
    """Sorted Monte Carlo draws of the KS distance to a normal with estimated mean and SD
    (the Lilliefors statistic) for samples of size `n`; seed-fixed, so p-values repeat."""
    rng = np.random.default_rng(20_061_229)
    out = np.empty(_LILLIEFORS_DRAWS)
    chunk = max(1, 2_000_000 // n)
    for start in range(0, _LILLIEFORS_DRAWS, chunk):
        stop = min(start + chunk, _LILLIEFORS_DRAWS)
        x = rng.standard_normal((stop - start, n))
        out[start:stop] = _ks_distance(x)
    return np.sort(out)


def _ks_distance(x: np.ndarray) -> np.ndarray:
    """Kolmogorov–Smirnov distance of each row of `x` to the normal with the row's own mean
    and SD (ddof=1)."""
    n = x.shape[-1]
    z = (x - x.mean(axis=-1, keepdims=True)) / x.std(axis=-1, ddof=1, keepdims=True)
    cdf = special.ndtr(np.sort(z, axis=-1))
    i = np.arange(1, n + 1)
    return np.maximum((i / n - cdf).max(axis=-1), (cdf - (i - 1) / n).max(axis=-1))


def _lilliefors(x: np.ndarray) -> tuple[float, float]:
    """The KS normality test with estimated mean and SD (Lilliefors), Monte Carlo p-value."""
    n = x.size
    if np.ptp(x) == 0.0:
        return math.nan, math.nan  # no spread: the test is undefined (reported as n/a)
    d = float(_ks_distance(x[None, :])[0])
    m = min(n, _LILLIEFORS_MAX_N)
    null = _lilliefors_null(m) * math.sqrt(m / n)
    exceed = null.size - np.searchsorted(null, d, side="left")
    return d, float((1 + exceed) / (1 + null.size))


@dataclasses.dataclass(frozen=True)
class ErrorStatistics:
    """Per-column summary of measurement errors (estimate minus reference), as in the thesis'
    Tables 3-1 and 3-2 plus Bland–Altman limits of agreement.

    Every field is a `(k,)` NumPy array (one entry per column / DOF) in the errors' units,
    except `names` and `level`.

    - `n`: number of finite errors used.
    - `bias`: mean error. `sd`: precision, the sample standard deviation (ddof = 1).
    - `rms`: root-mean-square error, $\\sqrt{\\bar{e^2}}$ (thesis §2.3.2). `mae`: mean |error|.
    - `t_quantile`: the two-tailed Student-t constant $t_{(1+\\ell)/2,\\,n-1}$ (2.001 for
      n = 60, 1.96 for n > 1000 at ℓ = 0.95, as in §3.2.4–3.2.5).
    - `pi_half_width`: the thesis' "95% PI" column: `t_quantile · sd`.
    - `pi_low`, `pi_high`: the prediction interval for one new error,
      $\\bar e \\mp t\\, s\\sqrt{1 + 1/n}$ (it includes the uncertainty of the bias itself).
    - `loa_low`, `loa_high`: Bland–Altman limits of agreement, $\\bar e \\mp z\\, s$
      (z = 1.96 at ℓ = 0.95).
    - `bias_low`, `bias_high`: confidence interval of the bias, $\\bar e \\mp t\\, s/\\sqrt n$.
    - `bias_p`: two-sided one-sample t-test p-value of "bias = 0" (the thesis ran an ANOVA
      with a Tukey post-hoc test per DOF against zero; for one DOF that is this t-test).
    - `normality_d`, `normality_p`: the Kolmogorov–Smirnov normality test with the mean and SD
      estimated from the data (Lilliefors; GraphPad Prism's KS test, as the thesis used), with
      a seed-fixed Monte Carlo p-value (resolution 0.001); p > 0.1 reads "normal". NaN
      (undefined) when all errors of the column are equal.

    The t-test and the prediction interval assume independent errors; errors of a smoothed
    track are autocorrelated, which makes `bias_p` too small.
    """

    names: tuple[str, ...]
    level: float
    n: np.ndarray
    bias: np.ndarray
    sd: np.ndarray
    rms: np.ndarray
    mae: np.ndarray
    t_quantile: np.ndarray
    pi_half_width: np.ndarray
    pi_low: np.ndarray
    pi_high: np.ndarray
    loa_low: np.ndarray
    loa_high: np.ndarray
    bias_low: np.ndarray
    bias_high: np.ndarray
    bias_p: np.ndarray
    normality_d: np.ndarray
    normality_p: np.ndarray

    FIELDS = ("n", "bias", "sd", "rms", "mae", "t_quantile", "pi_half_width", "pi_low",
              "pi_high", "loa_low", "loa_high", "bias_low", "bias_high", "bias_p",
              "normality_d", "normality_p")

    def row(self, name: str) -> dict[str, float]:
        """All statistics of one column as a dict."""
        if name not in self.names:
            raise ValueError(f"ErrorStatistics.row: unknown name {name!r}; names are "
                             f"{', '.join(self.names)}.")
        i = self.names.index(name)
        return {f: getattr(self, f)[i].item() for f in self.FIELDS}


def error_statistics(errors, *, level: float = 0.95, names=None) -> ErrorStatistics:
    """Bias, precision, RMS, prediction interval and limits of agreement of errors.

    The thesis' validation statistics (§3.2.4–3.2.5, Tables 3-1 and 3-2): bias = mean error,
    precision = SD, "95% PI" = $t_{0.975,\\,n-1} \\cdot$ SD from a two-tailed t-distribution,
    a t-test of the bias against zero and a Kolmogorov–Smirnov normality test; with the
    Bland–Altman limits of agreement and the RMS error (§2.3.2) alongside.

    Arguments:
        errors: `(N,)` or `(N, k)` errors (estimate minus reference), any units; NaN or inf
            entries are skipped per column. Each column needs at least 3 finite values.
        level: the coverage of the intervals (default 0.95).
        names: optional `k` column names (default `"0"`, `"1"`, …).

    Returns an [`ErrorStatistics`][diffpose.analysis.ErrorStatistics].
    """
    fn = "error_statistics"
    e = _as_float_array(errors, "errors", fn)
    level = _check_level(level, fn)
    if e.ndim == 1:
        e = e[:, None]
    if e.ndim != 2 or e.shape[0] == 0 or e.shape[1] == 0:
        raise ValueError(f"{fn}: errors must have shape (N,) or (N, k) with N, k > 0; got "
                         f"{np.shape(errors)}.")
    k = e.shape[1]
    if names is None:
        names = tuple(str(i) for i in range(k))
    else:
        names = tuple(names)
        if len(names) != k or not all(isinstance(s, str) for s in names):
            raise ValueError(f"{fn}: names must be {k} strings (one per column); got "
                             f"{names!r}.")
    z = float(stats.norm.ppf(0.5 + level / 2))
    cols: dict[str, np.ndarray] = {f: np.empty(k) for f in ErrorStatistics.FIELDS}
    cols["n"] = np.empty(k, dtype=np.int64)
    for j in range(k):
        x = e[:, j][np.isfinite(e[:, j])]
        n = x.size
        if n < 3:
            raise ValueError(f"{fn}: column {names[j]!r} has {n} finite error(s); at least 3 "
                             f"are needed for a standard deviation and its intervals.")
        bias = x.mean()
        sd = x.std(ddof=1)
        t = float(stats.t.ppf(0.5 + level / 2, n - 1))
        se = sd / math.sqrt(n)
        if se > 0:
            p = float(2 * stats.t.sf(abs(bias) / se, n - 1))
        else:
            p = 1.0 if bias == 0 else 0.0
        d, p_norm = _lilliefors(x)
        half_pi = t * sd * math.sqrt(1 + 1 / n)
        vals = dict(n=n, bias=bias, sd=sd, rms=math.sqrt(np.mean(x * x)),
                    mae=np.mean(np.abs(x)), t_quantile=t, pi_half_width=t * sd,
                    pi_low=bias - half_pi, pi_high=bias + half_pi, loa_low=bias - z * sd,
                    loa_high=bias + z * sd, bias_low=bias - t * se, bias_high=bias + t * se,
                    bias_p=p, normality_d=d, normality_p=p_norm)
        for f, v in vals.items():
            cols[f][j] = v
    return ErrorStatistics(names=names, level=level, **cols)


@dataclasses.dataclass(frozen=True)
class LagCheck:
    """Result of [`check_lag`][diffpose.analysis.check_lag].

    - `assessed`: False when the check could not be made (`reason` says why: the reference
      does not move, too few paired frames); the numeric fields are then None.
    - `lag_frames`: the estimated delay of the estimate behind the reference, frames
      (estimate(t) ≈ reference(t − lag); positive = the estimate lags). Sub-frame.
    - `se_frames`: its standard error (Newey–West, robust to autocorrelated errors).
    - `lag_s`, `se_s`: the same in seconds when a frame interval is known, else None.
    - `p_value`: two-sided test of "lag = 0"; `significant`: `p_value < 1 - level`.
    - `integer_lag`: the shift (frames) of the cross-correlation peak.
    - `lags`, `correlation`: the searched shifts and the combined normalised
      cross-correlation at each.
    - `at_search_limit`: the peak is at the end of the searched range (the true lag may be
      larger: pass a larger `max_lag_frames`).
    """

    assessed: bool
    reason: str
    lag_frames: float | None = None
    se_frames: float | None = None
    lag_s: float | None = None
    se_s: float | None = None
    p_value: float | None = None
    significant: bool | None = None
    integer_lag: int | None = None
    lags: np.ndarray | None = None
    correlation: np.ndarray | None = None
    at_search_limit: bool = False
    level: float = 0.95

    def summary(self) -> str:
        """One readable line."""
        if not self.assessed:
            return f"time lag: not assessed ({self.reason})"
        s = f"time lag: {self.lag_frames:+.3f} ± {self.se_frames:.3f} frames"
        # assessed: the numeric fields are set (se_s together with lag_s)
        if self.lag_s is not None:
            s += f" ({self.lag_s * 1e3:+.3f} ± {cast(float, self.se_s) * 1e3:.3f} ms)"
        verdict = "significant" if self.significant else "not significant"
        p_value = cast(float, self.p_value)
        p = f"p = {p_value:.3g}" if p_value > 0 else "p < 1e-300"
        s += f", {verdict} ({p})"
        if self.at_search_limit:
            s += "; the peak is at the end of the searched range"
        return s


def _shifted_pairs(est, ref, k):
    """`(est[t + k], ref[t])` over the overlapping frames."""
    T = est.shape[0]
    if k >= 0:
        return est[k:], ref[:T - k]
    return est[:T + k], ref[-k:]


def _pearson(a, b):
    """Per-column Pearson correlation over rows where both are finite (NaN-free output:
    columns with fewer than 3 pairs or no variance give 0)."""
    ok = np.isfinite(a) & np.isfinite(b)
    n = ok.sum(axis=0)
    a0 = np.where(ok, a, 0.0)
    b0 = np.where(ok, b, 0.0)
    nn = np.maximum(n, 1)
    am = a0.sum(axis=0) / nn
    bm = b0.sum(axis=0) / nn
    da = np.where(ok, a0 - am, 0.0)
    db = np.where(ok, b0 - bm, 0.0)
    sab = (da * db).sum(axis=0)
    saa = (da * da).sum(axis=0)
    sbb = (db * db).sum(axis=0)
    den = np.sqrt(saa * sbb)
    good = (n >= 3) & (den > 0)
    return np.where(good, sab / np.where(good, den, 1.0), 0.0)


def check_lag(estimate, reference, *, frame_interval_s=None, max_lag_frames=None,
              level: float = 0.95) -> LagCheck:
    """Is the estimate delayed relative to the reference? Cross-correlation plus a local fit.

    1. The integer shift `k` (|k| ≤ `max_lag_frames`) that maximises the normalised
       cross-correlation of the series, combined over columns with weights
       var(reference) / var(estimate − reference) (columns that barely move or are noisy,
       e.g. an out-of-plane translation, count little).
    2. At that shift the remaining sub-frame delay δ from the first-order model
       estimate(t + k) − reference(t) ≈ bias − δ · reference′(t) (pooled weighted least
       squares over columns), with a Newey–West (Bartlett) standard error so that smooth,
       autocorrelated errors do not make a lag look significant. The lag is `k − δ`.

    Arguments:
        estimate, reference: `(T,)` or `(T, k)` series sampled at the same uniformly spaced
            frames (e.g. the six DOFs of each method); NaN = missing.
        frame_interval_s: seconds per frame, to report the lag in seconds as well.
        max_lag_frames: the largest shift searched (default `min(50, T // 4)`).
        level: the test's confidence level (significant when p < 1 − level).

    Returns a [`LagCheck`][diffpose.analysis.LagCheck].
    """
    fn = "check_lag"
    est = _as_float_array(estimate, "estimate", fn)
    ref = _as_float_array(reference, "reference", fn)
    level = _check_level(level, fn)
    if est.ndim == 1:
        est = est[:, None]
    if ref.ndim == 1:
        ref = ref[:, None]
    if est.ndim != 2 or est.shape != ref.shape:
        raise ValueError(f"{fn}: estimate and reference must have the same shape (T,) or "
                         f"(T, k); got {np.shape(estimate)} and {np.shape(reference)}.")
    T = est.shape[0]
    if frame_interval_s is not None:
        dt = float(frame_interval_s)
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"{fn}: frame_interval_s must be positive and finite; got "
                             f"{frame_interval_s!r}.")
    else:
        dt = None
    if max_lag_frames is None:
        max_lag = max(1, min(50, T // 4))
    else:
        if isinstance(max_lag_frames, bool) or not isinstance(max_lag_frames,
                                                               (int, np.integer)):
            raise TypeError(f"{fn}: max_lag_frames must be an integer; got "
                            f"{type(max_lag_frames).__name__}.")
        max_lag = int(max_lag_frames)
        if max_lag < 1:
            raise ValueError(f"{fn}: max_lag_frames must be at least 1; got {max_lag}.")
    est[~np.isfinite(est)] = np.nan
    ref[~np.isfinite(ref)] = np.nan
    both = np.isfinite(est) & np.isfinite(ref)
    if both.sum(axis=0).max(initial=0) < 10:
        return LagCheck(False, "fewer than 10 frames where both series are present",
                        level=level)
    max_lag = min(max_lag, T - 10)
    if max_lag < 1:
        return LagCheck(False, "too few frames to shift the series", level=level)

    err0 = np.where(both, est - ref, 0.0)
    cnt = np.maximum(both.sum(axis=0), 1)
    var_err = ((err0 - err0.sum(0) / cnt) ** 2 * both).sum(0) / cnt
    ref0 = np.where(both, ref, 0.0)
    var_ref = ((ref0 - ref0.sum(0) / cnt) ** 2 * both).sum(0) / cnt
    scale = np.maximum(np.abs(ref0).max(axis=0), 1.0)
    moving = var_ref > (1e-12 * scale) ** 2
    if not np.any(moving):
        return LagCheck(False, "the reference does not move", level=level)
    w = np.where(moving, var_ref / np.maximum(var_err, 1e-300 + 1e-24 * var_ref), 0.0)
    w = w / w.sum()

    lags = np.arange(-max_lag, max_lag + 1)
    corr = np.array([float(np.dot(w, _pearson(*_shifted_pairs(est, ref, int(k)))))
                     for k in lags])
    k = int(lags[np.argmax(corr)])

    # Sub-frame refinement at shift k: e(t) = est(t + k) − ref(t) ≈ a − δ · ref'(t).
    e_shift, r_shift = _shifted_pairs(est, ref, k)
    vel = np.full_like(r_shift, np.nan)
    vel[1:-1] = 0.5 * (r_shift[2:] - r_shift[:-2])
    e = e_shift - r_shift
    ok = np.isfinite(e) & np.isfinite(vel) & moving[None, :]
    n_ok = ok.sum(axis=0)
    if n_ok.max(initial=0) < 10:
        return LagCheck(False, "fewer than 10 frames with a reference velocity", level=level)
    cnt = np.maximum(n_ok, 1)
    e = np.where(ok, e, 0.0)
    vel = np.where(ok, vel, 0.0)
    e = np.where(ok, e - e.sum(0) / cnt, 0.0)
    vel = np.where(ok, vel - vel.sum(0) / cnt, 0.0)
    svv = (vel * vel).sum(0)
    sve = (vel * e).sum(0)
    use = (n_ok >= 10) & (svv > 0)
    beta_d = np.where(use, sve / np.where(use, svv, 1.0), 0.0)
    resid_var = ((e - beta_d * vel) ** 2).sum(0) / np.maximum(n_ok - 2, 1)
    wd = np.where(use & (resid_var > 0), 1.0 / np.where(resid_var > 0, resid_var, 1.0), 0.0)
    if not np.any(wd > 0):
        # Noise-free, exactly lagged copies: the shift alone explains the data.
        wd = use.astype(np.float64)
    den = float((wd * svv).sum())
    beta = float((wd * sve).sum()) / den
    score = (wd * vel * (e - beta * vel)).sum(axis=1)
    n_t = score.size
    bandwidth = int(math.floor(4 * (n_t / 100.0) ** (2.0 / 9.0)))
    lrv = float(np.dot(score, score))
    for j in range(1, bandwidth + 1):
        lrv += 2 * (1 - j / (bandwidth + 1)) * float(np.dot(score[j:], score[:-j]))
    se = math.sqrt(max(lrv, 0.0)) / den
    lag = k - beta
    if se > 0:
        p = float(2 * stats.norm.sf(abs(lag) / se))
    else:
        p = 1.0 if lag == 0 else 0.0
    return LagCheck(
        assessed=True, reason="", lag_frames=lag, se_frames=se,
        lag_s=None if dt is None else lag * dt, se_s=None if dt is None else se * dt,
        p_value=p, significant=bool(p < 1 - level), integer_lag=k, lags=lags,
        correlation=corr, at_search_limit=abs(k) == max_lag, level=level)
