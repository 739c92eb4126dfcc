"""Disturbance sources for the cart force input ``d``.

White noise follows Simulink's Band-Limited White Noise block: a zero-mean Gaussian sequence with variance
``power / sample_s``, held for each sample (zero-order hold), so that its power spectral density matches that
of continuous white noise of the given noise power. The same function serves the HIL rig and the
continuous-time reference, so both see the very same samples for a given seed.
"""
from __future__ import annotations

import math

import numpy as np

from hil.errors import ConfigError

MAX_SAMPLES = 10_000_000  # 80 MB of samples; a scenario allows at most hil.rig.scenario.MAX_STEPS


def white_noise_samples(power: float, sample_s: float, duration_s: float, seed: int) -> np.ndarray:
    """Held samples of band-limited white noise covering ``[0, duration_s]``.

    Parameters
    ----------
    power : noise power (PSD height, N^2 s); 0 gives all zeros.
    sample_s : hold time of each sample (s).
    duration_s : length of the signal (s); one extra sample covers the end point.
    seed : seed of the numpy generator (PCG64).

    Returns
    -------
    numpy.ndarray of shape (ceil(duration_s / sample_s) + 1,): sample k holds on [k*sample_s, (k+1)*sample_s).
    """
    if not (math.isfinite(power) and power >= 0.0):
        raise ConfigError(f"disturbance.power must be a finite number >= 0, got {power!r}")
    if not (math.isfinite(sample_s) and sample_s > 0.0):
        raise ConfigError(f"disturbance.sample_s must be a finite number > 0, got {sample_s!r}")
    if not (math.isfinite(duration_s) and duration_s >= 0.0):
        raise ConfigError(f"run.duration_s must be a finite number >= 0, got {duration_s!r}")
    steps = duration_s / sample_s
    if steps > MAX_SAMPLES:
        raise ConfigError(f"disturbance.sample_s ({sample_s!r}) makes {steps:.3g} noise samples over "
                          f"{duration_s!r} s, more than {MAX_SAMPLES}")
    n = int(math.ceil(steps)) + 1
    rng = np.random.default_rng(seed)
    return rng.standard_normal(n) * math.sqrt(power / sample_s)


class HeldSignal:
    """A piecewise-constant signal ``samples[k]`` on ``[k*sample_s, (k+1)*sample_s)``, as a callable of t."""

    def __init__(self, samples: np.ndarray, sample_s: float) -> None:
        self._samples = [float(v) for v in samples]
        self.sample_s = float(sample_s)

    def __call__(self, t: float) -> float:
        k = int(t / self.sample_s + 1e-9)
        if k >= len(self._samples):
            k = len(self._samples) - 1
        return self._samples[k] if k >= 0 else 0.0

    def index(self, t: float) -> int:
        """Index of the sample that holds at time t."""
        return int(t / self.sample_s + 1e-9)
