"""Numba kernels of the narrow-band fast model: receive element responses at fc and the deposit of echo
impulses (see `fast.py`). Deterministic like all imaging kernels: one thread per output value, fixed
summation order."""
from __future__ import annotations

import cmath
import math

import numba
import numpy as np

from .transducer_kernels import band_elevation_factor, elevation_group_path, sub_element_geometry


@numba.njit(cache=True, nogil=True, parallel=True)
def receive_responses(pos, x_el, sub_offset, k_center, seg_length, small_distance, spreading_power, atten_np_m,
                      elevation, inv_focus, height, table, dy, r0, dr, e_lo, e_hi, resp, rm):
    """Narrow-band (fc; the elevation factor's magnitude over the band) element responses of the fast preset, for elements e_lo[i] <= e < e_hi[i] only (the
    receive aperture that can reach the image): resp (N, E) complex; rm (N, E) the echo's receive path: mean
    sub-element distance plus the elevation factor's group delay."""
    n_el = x_el.shape[0]
    n_sub = sub_offset.shape[0]
    for i in numba.prange(pos.shape[0]):
        r = np.empty((n_el, n_sub))
        amp = np.empty((n_el, n_sub))
        sub_element_geometry(pos[i, 0], pos[i, 1], pos[i, 2], x_el, sub_offset, k_center, seg_length,
                             small_distance, spreading_power, e_lo[i], e_hi[i], r, amp)
        for e in range(e_lo[i], e_hi[i]):
            s = 0j
            rsum = 0.0
            for m in range(n_sub):
                d = r[e, m]
                s += amp[e, m] * cmath.exp((-atten_np_m + 1j * k_center) * d)
                rsum += d
            rmean = rsum / n_sub
            s /= n_sub
            rm[i, e] = rmean
            if elevation:
                s *= band_elevation_factor(k_center, pos[i, 1], rmean, inv_focus, height, table, dy, r0, dr)
                rm[i, e] += elevation_group_path(k_center, pos[i, 1], rmean, inv_focus, height)
            resp[i, e] = s


@numba.njit(cache=True, nogil=True, parallel=True)
def deposit_echoes(buf, t0, fs, c, tx_delay, tx_weight, rx_weight, rm, e_lo, e_hi):
    """Echo impulses conj(tx_weight[i, a] rx_weight[i, e]) at tau = tx_delay[i, a] + rm[i, e] / c, deposited
    into buf (E, A, T) (samples at t0 + n / fs) with 4-point Lagrange weights, so that a later convolution
    with the pulse interpolates it at the fractional delay. Parallel over elements: each thread owns
    buf[e] and adds scatterers in index order."""
    n_el, n_ang, n_t = buf.shape
    for e in numba.prange(n_el):
        for i in range(tx_delay.shape[0]):
            if not (e_lo[i] <= e < e_hi[i]):
                continue
            rx_t = rm[i, e] / c
            for a in range(n_ang):
                pos = (tx_delay[i, a] + rx_t - t0) * fs
                n0 = int(math.floor(pos))
                if n0 < 1 or n0 > n_t - 3:
                    continue
                u = pos - n0
                w = rx_weight[i, e] * tx_weight[i, a]
                w = w.real - 1j * w.imag
                buf[e, a, n0 - 1] += w * (-u * (u - 1) * (u - 2) / 6)
                buf[e, a, n0] += w * ((u + 1) * (u - 1) * (u - 2) / 2)
                buf[e, a, n0 + 1] += w * (-(u + 1) * u * (u - 2) / 2)
                buf[e, a, n0 + 2] += w * ((u + 1) * u * (u - 1) / 6)
