"""Numba kernel of the beamformer (see `beamforming.py`). Deterministic: one thread per pixel, fixed
summation order."""
from __future__ import annotations

import cmath
import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, parallel=True)
def delay_and_sum(iq, received, t0, fs, inv_c, x_px, z_px, x_el, tx_delay, tx_rotation, half_aperture, hann, wc,
                  columns, out):
    """Coherently compounded delay-and-sum of baseband (I/Q) signals with linear interpolation, as pymust
    DASMTX does for each transmit: out[row, col] = sum_a sum_e w_e exp(i wc tau) IQ_ae(tau),
    tau = tx_delay[a, row, col] + |pixel - element| / c.

    iq (E, A, T) sampled at t0 + n / fs (element-major: one element's transmits stay in cache); an element
    with received[e] False adds nothing and is skipped (its I/Q is zero);
    tx_rotation = exp(i wc tx_delay), precomputed per grid so that the inner loop needs no complex
    exponential; half_aperture (H,) receive half-width per row (inf = all elements); hann: Hann weights
    across the aperture instead of pymust's rectangle. Parallel over columns, one pixel per thread, taken in
    the order `columns` (a permutation): the threads split that order into equal runs, so an interleaved
    order shares out the columns under a tilted probe's few receiving elements.
    """
    n_el, n_ang, n_t = iq.shape
    n_rows = z_px.shape[0]
    last = n_t - 2
    for j in numba.prange(columns.shape[0]):
        col = columns[j]
        x = x_px[col]
        tx = np.empty(n_ang)
        rot_re = np.empty(n_ang, dtype=np.float32)
        rot_im = np.empty(n_ang, dtype=np.float32)
        for row in range(n_rows):
            z = z_px[row]
            half = half_aperture[row]
            for a in range(n_ang):
                tx[a] = (tx_delay[a, row, col] - t0) * fs
                rot_re[a] = tx_rotation[a, row, col].real
                rot_im[a] = tx_rotation[a, row, col].imag
            e_first = np.searchsorted(x_el, x - half)
            e_last = np.searchsorted(x_el, x + half, side="right")
            pixel = 0j
            for e in range(e_first, e_last):
                if not received[e]:
                    continue
                dx = x - x_el[e]
                weight = 1.0
                if hann and math.isfinite(half):
                    weight = 0.5 + 0.5 * math.cos(math.pi * dx / half)
                rx = math.sqrt(dx * dx + z * z) * inv_c
                rx_samples = rx * fs
                acc_re = np.float32(0.0)
                acc_im = np.float32(0.0)
                for a in range(n_ang):
                    pos = tx[a] + rx_samples
                    if pos < 0 or pos > last:
                        continue
                    n = int(pos)
                    u = np.float32(pos - n)
                    lo = iq[e, a, n]
                    hi = iq[e, a, n + 1]
                    s_re = lo.real + u * (hi.real - lo.real)
                    s_im = lo.imag + u * (hi.imag - lo.imag)
                    acc_re += s_re * rot_re[a] - s_im * rot_im[a]
                    acc_im += s_re * rot_im[a] + s_im * rot_re[a]
                pixel += weight * complex(acc_re, acc_im) * cmath.exp(1j * wc * rx)
            out[row, col] = pixel
