"""Image and scatterer metrics as the paper uses them (plain functions on arrays).

Speckle (DESIGN.md, Metrics): in a homogeneous region the envelope A of fully developed speckle is Rayleigh
distributed; its SNR mean / std is sqrt(pi / (4 - pi)) = 1.913 whatever the scale.
"""
from __future__ import annotations

import math

import numpy as np

FULLY_DEVELOPED_SPECKLE_SNR = math.sqrt(math.pi / (4 - math.pi))  # 1.913
RAYLEIGH_KL_BINS = 32
RAYLEIGH_TAIL = 1e-4  # the last finite bin edge is the fitted Rayleigh quantile 1 - RAYLEIGH_TAIL


def envelope_snr(envelope_samples) -> float:
    """Envelope SNR = mean / std (population std) of the samples; 1.913 for fully developed speckle."""
    a = np.asarray(envelope_samples, dtype=float).ravel()
    if a.size == 0:
        raise ValueError("envelope_snr: no samples")
    std = float(a.std())
    return float(a.mean()) / std if std > 0 else math.inf


def rayleigh_kl_divergence(envelope_samples, bins: int = RAYLEIGH_KL_BINS) -> float:
    """KL divergence D(P || R) of the envelope's histogram P from the Rayleigh law R fitted by
    sigma^2 = <A^2> / 2, in nats.

    Histogram: `bins` - 1 equal-width bins on [0, a_max], a_max the fitted Rayleigh quantile at
    1 - 1e-4 (4.29 sigma), plus one open bin [a_max, inf), so that every sample is counted and no bin of R
    is empty. R's bin probabilities are exact differences of its CDF (not the density at bin centres), so a
    sample drawn from the fitted law has expectation ~ (bins - 1) / (2 n) for n *independent* samples: the
    finite-sample floor. Image pixels are correlated: count speckle cells, not pixels, when judging a value
    against that floor (with 32 bins and 1000 cells the floor is 0.016).
    """
    a = np.asarray(envelope_samples, dtype=float).ravel()
    if a.size == 0:
        raise ValueError("rayleigh_kl_divergence: no samples")
    if bins < 2:
        raise ValueError(f"rayleigh_kl_divergence: bins: got {bins}, expected >= 2")
    sigma2 = float(np.mean(a * a)) / 2
    if not sigma2 > 0:
        raise ValueError("rayleigh_kl_divergence: all samples are zero")
    a_max = math.sqrt(-2 * sigma2 * math.log(RAYLEIGH_TAIL))
    edges = np.append(np.linspace(0.0, a_max, bins), np.inf)
    counts, _ = np.histogram(a, bins=edges)
    p = counts / a.size
    cdf = 1 - np.exp(-edges ** 2 / (2 * sigma2))
    q = np.diff(cdf)
    nonzero = p > 0
    return float(np.sum(p[nonzero] * np.log(p[nonzero] / q[nonzero])))


def image_correlation(a, b) -> float:
    """Normalised (Pearson) correlation coefficient of two images of the same shape."""
    a = np.asarray(a, dtype=float).ravel()
    b = np.asarray(b, dtype=float).ravel()
    a, b = a - a.mean(), b - b.mean()
    return float(a @ b / math.sqrt(float(a @ a) * float(b @ b)))


def unit_cube_discrepancy(points, lower, upper) -> float:
    """L2-star discrepancy (scipy.stats.qmc, method 'L2-star', unsquared) of points in the box
    [lower, upper], scaled to the unit cube. For n iid uniform points in 3-D its square averages
    (2^-3 - 3^-3) / n. Cost grows as n^2: keep n to some 10^4."""
    from scipy.stats import qmc
    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    return float(qmc.discrepancy((np.asarray(points) - lower) / (upper - lower), method="L2-star"))
