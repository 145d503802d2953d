"""Noise laws: the parameters one element is perceived under, drawn for varied conditions.

A law is a row (amplitude, ℓ, σ_w, miss_prob0) — `LAW_COLUMNS`: the factor on the along-line
amplitudes σ_t(d), σ_n(d) (1 = the scenario's), the along-line length scale ℓ (metres), the
white-noise σ (metres, 0 when white noise is off) and the range-independent miss probability.
Without ``[noise.vary]`` every element has `fixed_law`; with it, `draw_laws` maps uniforms to
laws (`simbench.perception.config.VaryNoise`), so the caller decides which generator and how
many uniforms a law costs (`LAW_UNIFORMS`, whatever is varied: the stream of a scene does not
depend on which parameters vary).
"""

from __future__ import annotations

import numpy as np
from scipy.special import ndtr, ndtri

from simbench.perception.config import NoiseConfig

LAW_COLUMNS = ("amplitude", "length_scale", "white_sigma", "miss_prob0")
NUM_LAW = len(LAW_COLUMNS)
AMPLITUDE, LENGTH_SCALE, WHITE_SIGMA, MISS_PROB0 = range(NUM_LAW)
LAW_UNIFORMS = 5
"""Uniforms per drawn law: amplitude, ℓ = 0 or not, ℓ, σ_w, miss probability."""


def fixed_law(cfg: NoiseConfig) -> np.ndarray:
    """(4,) float64, the law of every element when nothing varies."""
    white = cfg.white.sigma if cfg.white.enabled else 0.0
    return np.array([1.0, cfg.along_line.length_scale, white, cfg.effects.miss_prob0], np.float64)


def draw_laws(cfg: NoiseConfig, u: np.ndarray) -> np.ndarray:
    """Laws (n, 4) float64 from uniforms u (n, `LAW_UNIFORMS`) in [0, 1), by `cfg.vary`.

    amplitude: truncated log-normal by inverse CDF, exp(log m + s·Φ⁻¹(Φ(α) + u·(Φ(β) − Φ(α))))
    with α, β the standardised log bounds; ℓ: uniform or log-uniform over its range, then 0
    where the second uniform falls below `length_scale_zero`; σ_w and miss_prob0: uniform.
    """
    v = cfg.vary
    u = np.asarray(u, np.float64)
    law = np.tile(fixed_law(cfg), (len(u), 1))
    if v.amplitude_log_sigma > 0.0:
        s, m = v.amplitude_log_sigma, np.log(v.amplitude_median)
        lo = ndtr((np.log(v.amplitude_min) - m) / s)
        hi = ndtr((np.log(v.amplitude_max) - m) / s)
        z = ndtri(lo + u[:, 0] * (hi - lo))
        amp = np.exp(m + s * z)
        law[:, AMPLITUDE] = np.clip(amp, v.amplitude_min, v.amplitude_max)
    else:
        law[:, AMPLITUDE] = v.amplitude_median
    if v.length_scale is not None:
        a, b = v.length_scale
        if v.length_scale_law == "log-uniform":
            law[:, LENGTH_SCALE] = np.exp(np.log(a) + u[:, 2] * (np.log(b) - np.log(a)))
        else:
            law[:, LENGTH_SCALE] = a + u[:, 2] * (b - a)
    law[u[:, 1] < v.length_scale_zero, LENGTH_SCALE] = 0.0
    if v.white_sigma is not None:
        a, b = v.white_sigma
        law[:, WHITE_SIGMA] = a + u[:, 3] * (b - a)
    if v.miss_prob0 is not None:
        a, b = v.miss_prob0
        law[:, MISS_PROB0] = a + u[:, 4] * (b - a)
    return law


__all__ = [
    "AMPLITUDE",
    "LAW_COLUMNS",
    "LAW_UNIFORMS",
    "LENGTH_SCALE",
    "MISS_PROB0",
    "NUM_LAW",
    "WHITE_SIGMA",
    "draw_laws",
    "fixed_law",
]
