import math

import numpy as np
import pytest

from deformus_ros.metrics import (FULLY_DEVELOPED_SPECKLE_SNR, RAYLEIGH_KL_BINS, envelope_snr,
                                  rayleigh_kl_divergence)


def test_rayleigh_samples():
    rng = np.random.default_rng(0)
    n = 20000
    samples = rng.rayleigh(3.0, n)
    assert envelope_snr(samples) == pytest.approx(FULLY_DEVELOPED_SPECKLE_SNR, abs=0.03)
    assert FULLY_DEVELOPED_SPECKLE_SNR == pytest.approx(1.913, abs=1e-3)
    # the finite-sample floor (bins - 1) / (2 n), averaged over draws, and independent of the scale
    kl = np.mean([rayleigh_kl_divergence(rng.rayleigh(0.01, n)) for _ in range(20)])
    assert kl == pytest.approx((RAYLEIGH_KL_BINS - 1) / (2 * n), rel=0.3)


def test_non_rayleigh_samples_diverge():
    rng = np.random.default_rng(1)
    n = 20000
    rician = np.abs(4 + rng.standard_normal(n) + 1j * rng.standard_normal(n))  # a strong coherent component
    assert rayleigh_kl_divergence(rician) > 0.3
    assert envelope_snr(rician) > 3
    assert rayleigh_kl_divergence(rng.uniform(0, 1, n)) > 0.1


def test_degenerate_input():
    assert envelope_snr(np.ones(10)) == math.inf
    with pytest.raises(ValueError):
        envelope_snr([])
    with pytest.raises(ValueError):
        rayleigh_kl_divergence(np.zeros(5))
    with pytest.raises(ValueError):
        rayleigh_kl_divergence([1.0, 2.0], bins=1)
