"""Online estimate of the setpoint -> response delay (link latency + PX4's rate-loop dead time).

The companion sends a body-rate setpoint every tick and receives PX4's body rates (ATTITUDE) back.
PX4's rate loop, as the controller models it (``lateral.rate_tau_s``), follows the setpoint like a
first-order lag of time constant ``tau`` after a dead time ``D``: the link latency up, PX4's own
dead time, the telemetry's way back. The controller's delay lines need exactly that ``D`` (the RC
and the observers compare the measured output with the input the plant got ``D`` ago) and the plan
sends its rate feed-forward ``D`` early. A wrong ``D`` is what breaks the landing above ~22 ms of
link latency on our SITL (issue 16).

The fit
-------
Over a window of ``n`` ticks, ``cmd[k]`` is the rate setpoint computed at tick ``k`` (held over
``(k, k + 1]``) and ``meas[k]`` the rate the estimate held at tick ``k``. The model response is the
first-order lag of the command, discretised exactly for a zero-order hold::

    y0[k + 1] = a y0[k] + (1 - a) cmd[k],    a = exp(-dt / tau)

so ``y0[k]`` depends on commands up to ``k - 1``: delay 0 is the controller's convention too (its
delay line with 0 ticks hands the RC the input of the last period). For a delay ``d = (i + f) dt``
the delayed response is ``(1 - f) y0[k - i] + f y0[k - i - 1]`` (linear interpolation: ``y0`` is
smooth on the scale of a tick when ``tau >> dt``). For each candidate ``d`` on a grid of
``step_s``, ``meas ≈ gain * y0(k - d) + offset`` is solved by least squares per axis over the same
samples for every candidate; the delay with the least summed squared residual wins and is refined
by a parabola through it and its two neighbours. Commands and rates of several axes (roll, pitch)
share one delay.

Because the lag ``tau`` is fixed to the controller's model, a rate loop slower than modelled shows
up as a longer ``D`` (at low frequencies ``atan(w tau) + w D`` is the phase either way): the fit
returns the delay that makes *the controller's* model match, which is what its delay lines need.

In closed loop the command depends on earlier measurements; measurement noise at tick ``k`` only
enters commands from ``k`` on, which the model response at ``k`` (commands up to ``k - 1 - d``)
does not contain, so white measurement noise does not bias the fit. A fit is accepted only with
enough excitation (rms of the command about its mean) and a good fit (``r2``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from companion.errors import ConfigError

__all__ = ["DelayFit", "LatencyConfig", "LatencyTracker", "first_order_response", "fit_dead_time",
           "rate_delay_from_fit"]


@dataclass(frozen=True)
class LatencyConfig:
    """``[latency]``: the online estimate of the setpoint -> body-rate response delay.

    Defaults: the first fit 1 s into the settle hover (``mission.settle_s`` 2 s), then every 0.5 s
    over the last 2 s; the thresholds are from the lockstep SITL's hover (rate commands 0.16-0.18
    rad/s rms; r2 of the fit 0.61-0.88 at the configured 10 ms, 0.85-1.0 at 20-40 ms) and reject a
    vehicle at rest (no excitation). While holding before a landing plan, every accepted fit is
    handed to the controller (:meth:`~companion.core.FlightCore.command` ``plan`` freezes it).
    """

    enabled: bool = True                       # fit in flight and hand the estimate to the controller at the plan
    window_s: float = 2.0                      # s, samples one fit uses at most (rate setpoint and ATTITUDE rates, per tick)
    min_window_s: float = 1.0                  # s, the first regular fit once this much is in (the settle hover is 2 s,
                                               # the plan is requested mission.plan_lead_s before its end)
    update_s: float = 0.5                      # s, time between regular fits
    quick_window_s: float = 0.32               # s, until a fit is accepted, quick fits from this much on (>= 2 max_delay_s):
                                               # with the configured 10 ms and 40-60 ms of round trip on the lockstep SITL
                                               # the hover oscillates at ~3 Hz from OFFBOARD on and reaches the 15 deg or
                                               # 0.25 m tracking limit 0.6-0.7 s later (campaign runs 1:36, 1:56), before
                                               # the first regular fit; quick fits after 0.4 s still lost 1:49, 1:56, 1:159
    search_update_s: float = 0.1               # s, time between quick fits (before the first regular one, until one is accepted)
    quick_min_excitation_rad_s: float = 0.5    # rad/s, a quick fit is accepted only with this much rate command (rms about
                                               # its mean): the oscillating loop it is for gave 1.3-2.2 rad/s at 0.4 s after
                                               # OFFBOARD (runs 1:36, 1:49, 1:56), the quiet hover 0.16-0.34 (lockstep demo,
                                               # seeds 0-9): quiet hovers then fly bit for bit as with regular fits only
    max_delay_s: float = 0.15                  # s, largest delay searched (link latency + PX4 rate-loop dead time)
    step_s: float = 0.0005                     # s, grid of the search (refined by a parabola)
    band_tau_s: float = 0.015                  # s, both signals low-passed by two first-order sections of this (~10 Hz):
                                               # the fit holds where the controller needs the phase, not at 40-125 Hz
    min_excitation_rad_s: float = 0.01         # rad/s, rms of the rate command about its mean below which no fit is made
    min_r2: float = 0.85                       # fraction of the measured rate variance the fit must explain: the SITL's
                                               # quiet hover at the configured latency gives 0.61-0.88 (mostly sensor noise,
                                               # fits scattered by +-8 ms), an under-damped loop (20-40 ms) 0.85-1.0
    fit_offset_s: float = 0.008                # s, what the fit reads beyond latency + lateral.rate_delay_s on a vehicle of
                                               # known latency (its rate loop is not exactly the first-order model), subtracted;
                                               # default: 30 lockstep SITL landings (0-40 ms, seeds 0-2, mismatch none/paper),
                                               # fits over the first 1-1.5 s of the settle hover read +5..+18 ms (+3..+10 at
                                               # 0-10 ms). Measure: fly at a known latency, read fit_delay_s of /latency in the log
    deadband_s: float = 0.008                  # s, the configured latency is kept while the estimate is within this of it:
                                               # accepted hover fits at the configured 10 ms on the SITL read 10-17 ms in
                                               # 19 of 20 landings (seeds 0-9, mismatch none/paper), one 23 ms

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"latency.enabled = {self.enabled!r}: expected true or false")
        for name, lo, hi in (("window_s", 0.2, 60.0), ("min_window_s", 0.2, 60.0), ("update_s", 0.01, 60.0),
                             ("search_update_s", 0.01, 60.0), ("quick_window_s", 0.2, 60.0),
                             ("quick_min_excitation_rad_s", 0.0, 100.0), ("max_delay_s", 0.0, 1.0),
                             ("step_s", 1e-5, 0.01), ("band_tau_s", 0.0, 1.0), ("fit_offset_s", -0.1, 0.1), ("min_excitation_rad_s", 0.0, 10.0), ("min_r2", 0.0, 1.0),
                             ("deadband_s", 0.0, 1.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise ConfigError(f"latency.{name} = {v!r}: allowed range [{lo}, {hi}]")
        if self.min_window_s > self.window_s:
            raise ConfigError(f"latency.min_window_s = {self.min_window_s!r}: must not exceed "
                              f"latency.window_s ({self.window_s!r})")
        if self.quick_window_s > self.min_window_s:
            raise ConfigError(f"latency.quick_window_s = {self.quick_window_s!r}: must not exceed "
                              f"latency.min_window_s ({self.min_window_s!r})")
        if self.max_delay_s >= self.quick_window_s / 2:
            raise ConfigError(f"latency.max_delay_s = {self.max_delay_s!r}: must be below half of "
                              f"latency.quick_window_s ({self.quick_window_s!r})")
        if self.max_delay_s >= self.min_window_s / 2:
            raise ConfigError(f"latency.max_delay_s = {self.max_delay_s!r}: must be below half of "
                              f"latency.min_window_s ({self.min_window_s!r})")


@dataclass(frozen=True, slots=True)
class DelayFit:
    """Result of :func:`fit_dead_time`.

    Attributes
    ----------
    delay_s : float
        Dead time before the first-order lag, s.
    gain : (k,) tuple of float
        Per axis: measured rate per unit of model response.
    r2 : float
        Fraction of the measured rates' variance (about their means) the model explains.
    excitation_rad_s : float
        Rms of the command about its mean (all axes), rad/s.
    n : int
        Samples the residual is summed over (per axis).
    """

    delay_s: float
    gain: tuple[float, ...]
    r2: float
    excitation_rad_s: float
    n: int


def first_order_response(cmd: np.ndarray, dt_s: float, tau_s: float) -> np.ndarray:
    """ZOH-exact first-order lag of ``cmd`` (axis 0 = time), started at ``cmd[0]`` (steady state).

    ``y[0] = cmd[0]``, ``y[k + 1] = a y[k] + (1 - a) cmd[k]``, ``a = exp(-dt / tau)``.

    Raises
    ------
    ConfigError
        ``dt_s`` or ``tau_s`` not finite and > 0.
    """
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ConfigError(f"dt_s: expected finite > 0, got {dt_s!r}")
    if not (math.isfinite(tau_s) and tau_s > 0):
        raise ConfigError(f"tau_s: expected finite > 0, got {tau_s!r}")
    u = np.asarray(cmd, dtype=float)
    a = math.exp(-dt_s / tau_s)
    # y[k] = a y[k-1] + (1 - a) u[k-1]: the filter (1 - a) z^-1 / (1 - a z^-1), its state (= y[0],
    # the numerator having no direct term) at rest at u[0]
    y, _ = lfilter([0.0, 1.0 - a], [1.0, -a], u, axis=0, zi=np.asarray(u[:1], dtype=float))
    return y


def fit_dead_time(cmd: np.ndarray, meas: np.ndarray, dt_s: float, tau_s: float, max_delay_s: float,
                  step_s: float = 0.0005, band_tau_s: float = 0.015) -> DelayFit:
    """Least-squares dead time of ``meas ≈ gain * lag_tau(cmd)(t - d) + offset`` (module docstring).

    Parameters
    ----------
    cmd, meas : (n,) or (n, k) ndarray
        Rate setpoint and measured rate per tick (columns: axes sharing the delay), rad/s.
    dt_s : float
        Tick period, s.
    tau_s : float
        Lag of the rate loop the controller models, s.
    max_delay_s : float
        Largest delay searched, s (>= 0; the window must be longer than it plus 10 ticks).
    step_s : float
        Grid of the search, s.
    band_tau_s : float
        Both signals are low-passed alike (two first-order sections of this time constant, s; 0:
        none) before the fit: in hover the closed loop's rate command has most of its power at
        40-125 Hz, where PX4's rate loop is not the first-order model, and the fit must hold where
        the controller needs the phase (up to ~10 Hz).

    Raises
    ------
    ConfigError, DimensionError
        Bad parameters, ``cmd`` and ``meas`` of different shapes, a window too short.
    """
    from companion.errors import DimensionError  # noqa: PLC0415
    u = np.asarray(cmd, dtype=float)
    y = np.asarray(meas, dtype=float)
    if u.ndim == 1:
        u = u[:, None]
    if y.ndim == 1:
        y = y[:, None]
    if u.shape != y.shape or u.ndim != 2:
        raise DimensionError(f"cmd, meas: expected the same (n,) or (n, k) shape, got {np.shape(cmd)} and "
                             f"{np.shape(meas)}")
    if not (math.isfinite(max_delay_s) and max_delay_s >= 0):
        raise ConfigError(f"max_delay_s: expected finite >= 0, got {max_delay_s!r}")
    if not (math.isfinite(step_s) and step_s > 0):
        raise ConfigError(f"step_s: expected finite > 0, got {step_s!r}")
    n = u.shape[0]
    i_max = int(math.floor(max_delay_s / dt_s)) + 1
    if n < i_max + 13:
        raise DimensionError(f"cmd: expected at least {i_max + 13} samples for max_delay_s {max_delay_s!r}, got {n}")
    # the same [1, 2, 1] / 4 smoothing of both: it zeroes the content at half the tick rate, which the
    # first-order model keeps (a rate loop of higher order does not) and which the linear
    # interpolation of a half-tick shift would otherwise cancel, biasing the fit towards half ticks
    y0 = _smooth(first_order_response(u, dt_s, tau_s))
    y = _smooth(y)
    if band_tau_s > 0:
        y0 = first_order_response(first_order_response(y0, dt_s, band_tau_s), dt_s, band_tau_s)
        y = first_order_response(first_order_response(y, dt_s, band_tau_s), dt_s, band_tau_s)
    start = i_max + 2
    ym = y[start:]
    yc = ym - ym.mean(axis=0)
    sst = float(np.sum(yc * yc))
    m = ym.shape[0]
    # the model response at every whole-tick shift s = 0 .. i_max (columns), centred; a delay of
    # (i + f) ticks is (1 - f) column i + f column i + 1, so its least-squares gain and residual
    # follow from the Gram matrix of the columns (one product instead of a pass per candidate)
    cols = i_max + 1
    gram, cross = _shift_gram(y0, yc, start, cols)
    delays = np.arange(0.0, max_delay_s + 0.5 * step_s, step_s)
    q = delays / dt_s
    ii = np.minimum(np.floor(q).astype(int), cols - 2)
    f = q - ii
    g0, g1 = 1.0 - f, f
    sxx = g0 * g0 * gram[:, ii, ii] + 2.0 * g0 * g1 * gram[:, ii, ii + 1] + g1 * g1 * gram[:, ii + 1, ii + 1]
    sxy = g0 * cross[:, ii] + g1 * cross[:, ii + 1]
    gains = np.where(sxx > 0, sxy / np.where(sxx > 0, sxx, 1.0), 0.0).T      # (candidates, k)
    sse = sst - np.sum(gains.T * sxy, axis=0)
    j = int(np.argmin(sse))
    d_best = float(delays[j])
    if 0 < j < delays.size - 1:
        s0, s1, s2 = sse[j - 1], sse[j], sse[j + 1]
        den = s0 - 2.0 * s1 + s2
        if den > 0:
            d_best += 0.5 * step_s * (s0 - s2) / den
    uc = u[start:] - u[start:].mean(axis=0)
    exc = float(math.sqrt(np.mean(uc * uc))) if m else 0.0
    r2 = 1.0 - float(sse[j]) / sst if sst > 0 else 0.0
    return DelayFit(d_best, tuple(float(g) for g in gains[j]), r2, exc, m)


def _shift_gram(y0: np.ndarray, yc: np.ndarray, start: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """Per axis, the Gram matrix of the centred columns ``x_s = y0[start - s : start - s + m]``,
    ``s = 0 .. cols - 1`` (``m = len(yc)``), and their products with ``yc`` (centred): (k, cols, cols)
    and (k, cols). From running sums of lagged products, without BLAS (whose threads cost
    milliseconds on a busy 2-core computer, in the control loop)."""
    n, k = y0.shape
    m = yc.shape[0]
    s = np.arange(cols)
    s1 = np.concatenate([np.zeros((1, k)), np.cumsum(y0, axis=0)])
    mean = (s1[start - s + m] - s1[start - s]) / m                     # (cols, k)
    gram = np.empty((k, cols, cols))
    for d in range(cols):
        sp = np.concatenate([np.zeros((1, k)), np.cumsum(y0[d:] * y0[:n - d], axis=0)])
        ss = s[:cols - d]
        lo = start - ss - d
        g = sp[lo + m] - sp[lo] - m * mean[ss] * mean[ss + d]          # (cols - d, k)
        gram[:, ss, ss + d] = g.T
        gram[:, ss + d, ss] = g.T
    cross = np.empty((k, cols))
    for a in range(k):
        c = np.correlate(y0[:, a], yc[:, a], "valid")                  # c[l] = sum_j y0[l + j] yc[j]
        cross[a] = c[start - s]
    return gram, cross


def _smooth(x: np.ndarray) -> np.ndarray:
    """``[1, 2, 1] / 4`` along axis 0 (causal: ``out[k]`` from ``x[k - 2..k]``; the first two rows
    repeat ``x[0]``), a delay of one tick that both signals get alike."""
    out = np.empty_like(x)
    out[2:] = 0.25 * x[:-2] + 0.5 * x[1:-1] + 0.25 * x[2:]
    out[:2] = x[0]
    return out


def rate_delay_from_fit(delay_s: float, rate_delay_s: float) -> float:
    """The link latency the controller's ``latency_s`` stands for, given a fitted total delay of the
    rate path and the rate loop's own configured dead time ``rate_delay_s``: ``delay - rate_delay``,
    never below 0."""
    return max(0.0, delay_s - rate_delay_s)


class LatencyTracker:
    """Ring buffer of (rate setpoint, measured rate) per tick and the latest accepted fit.

    ``push`` every tick (cheap); once ``min_window_s`` of samples is in and from then every
    ``update_s`` it refits over the last ``window_s`` (or all there is); before that, from
    ``quick_window_s`` on and until one is accepted, it makes quick fits every ``search_update_s``,
    accepted only with ``quick_min_excitation_rad_s`` of excitation (an oscillating loop)
    (:func:`fit_dead_time`: 2.0 ms for a 2 s window of 2 axes at 250 Hz on the 2-core test machine
    under load, inside the tick that makes it). ``estimate_s`` is the
    latest accepted fit's delay (None before one), ``last_fit`` the latest fit, accepted or not.
    """

    def __init__(self, cfg: LatencyConfig, dt_s: float, tau_s: float, axes: int = 2) -> None:
        if not isinstance(cfg, LatencyConfig):
            raise ConfigError(f"latency: expected LatencyConfig, got {type(cfg).__name__}")
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ConfigError(f"dt_s: expected finite > 0, got {dt_s!r}")
        self.cfg = cfg
        self.dt_s = float(dt_s)
        self.tau_s = float(tau_s)
        self._n_min = max(int(round(cfg.min_window_s / dt_s)), int(cfg.max_delay_s / dt_s) + 14)
        self._n = max(int(round(cfg.window_s / dt_s)), self._n_min)
        self._every = max(1, int(round(cfg.update_s / dt_s)))
        self._every_search = max(1, int(round(cfg.search_update_s / dt_s)))
        self._n_quick = min(max(int(round(cfg.quick_window_s / dt_s)), int(cfg.max_delay_s / dt_s) + 14), self._n_min)
        # a fit over fewer samples than a regular one's first (min_window_s) is a quick fit
        self._m_regular = self._n_min - (int(math.floor(cfg.max_delay_s / dt_s)) + 3)
        self._cmd = np.zeros((self._n, axes))
        self._meas = np.zeros((self._n, axes))
        self._count = 0
        self.estimate_s: float | None = None
        self.last_fit: DelayFit | None = None
        self.fits = 0
        self.accepted = 0

    def reset(self) -> None:
        """Forget the samples (a gap in the command stream: the window must be contiguous); the
        accepted estimate is kept."""
        self._count = 0

    def push(self, cmd: tuple[float, ...], meas: tuple[float, ...]) -> DelayFit | None:
        """Add one tick; returns the fit when one was made this tick (accepted or not)."""
        k = self._count % self._n
        self._cmd[k] = cmd
        self._meas[k] = meas
        self._count += 1
        cnt = self._count
        regular = cnt >= self._n_min and (cnt - self._n_min) % self._every == 0
        quick = (self.estimate_s is None and self._n_quick <= cnt < self._n_min
                 and (cnt - self._n_quick) % self._every_search == 0)
        if not (regular or quick):
            return None
        k0 = cnt % self._n
        order = np.r_[k0:self._n, 0:k0] if cnt >= self._n else np.arange(cnt)
        c, m = self._cmd[order], self._meas[order]
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(m))):
            return None
        fit = fit_dead_time(c, m, self.dt_s, self.tau_s, self.cfg.max_delay_s, self.cfg.step_s,
                            self.cfg.band_tau_s)
        self.last_fit = fit
        self.fits += 1
        if self.accepts(fit):
            self.estimate_s = fit.delay_s
            self.accepted += 1
        return fit

    def accepts(self, fit: DelayFit) -> bool:
        """Enough excitation (a quick fit, over fewer samples than ``min_window_s`` gives:
        ``quick_min_excitation_rad_s``), a good fit, a delay inside the search range and a plausible gain."""
        c = self.cfg
        exc = c.min_excitation_rad_s if fit.n >= self._m_regular else max(c.min_excitation_rad_s, c.quick_min_excitation_rad_s)
        return (fit.excitation_rad_s >= exc and fit.r2 >= c.min_r2
                and 0.0 <= fit.delay_s < c.max_delay_s and all(0.5 <= g <= 2.0 for g in fit.gain))
