"""Numba kernels of the transducer's radiation: the elevation factor of a focused element (multi-Gaussian
beam model) and the response of one point to the sub-elements of the array.

Every kernel writes each output value from one thread and sums it in a fixed order, so results are
bit-identical from run to run. Kernels take arrays and scalars only, in the loop structure a CUDA port would
keep (one GPU thread per output value).
"""
from __future__ import annotations

import cmath
import math

import numba
import numpy as np

# Multi-Gaussian beam model of a rectangular elevation aperture (4 terms, the SIMUS/PFIELD choice):
# rect(y / H) ~= sum_n A_n exp(-B_n y^2 / H^2).
MGBM_A32 = np.array([0.187 + 0.275j, 0.288 - 1.954j, 0.187 - 0.275j, 0.288 + 1.954j], np.complex64)
MGBM_B32 = np.array([4.558 - 25.59j, 8.598 - 7.924j, 4.558 + 25.59j, 8.598 + 7.924j], np.complex64)
EPS32 = 1.1921e-07  # float32 epsilon, as SIMUS uses it in the angle and obliquity terms
EPS16 = 1e-16


@numba.njit(cache=True, nogil=True)
def elevation_factor(k, y, rm, inv_focus, height):
    """Elevation radiation factor of an element of height `height` focused at 1 / inv_focus, at wavenumber
    k, for a point at elevation y and distance rm (paraxial Fresnel integral, multi-Gaussian beam model):
    sum_n A_n sqrt(pi t_n) exp(k^2 beta2 t_n / 4 + k gamma), t_n = 1 / (k alpha + B_n / H^2),
    alpha = i (1/focus - 1/rm) / 2, gamma = i y^2 / (2 rm), beta2 = -(y / rm)^2.

    Written in float32 real arithmetic (3x faster than complex128 cmath; relative error < 2e-4): it is the
    reference preset's most frequent transcendental work.
    """
    k = np.float32(k)
    y = np.float32(y)
    inv_rm = np.float32(1.0) / np.float32(rm)
    k_alpha = np.float32(0.5) * k * (np.float32(inv_focus) - inv_rm)  # k alpha = i k_alpha
    k_gamma = np.float32(0.5) * k * y * y * inv_rm  # k gamma = i k_gamma
    k_beta = np.float32(-0.25) * k * k * (y * inv_rm) ** 2  # k^2 beta2 / 4
    inv_h2 = np.float32(1.0) / np.float32(height * height)
    total_re = np.float32(0.0)
    total_im = np.float32(0.0)
    for n in range(4):
        d_re = MGBM_B32[n].real * inv_h2
        d_im = k_alpha + MGBM_B32[n].imag * inv_h2
        den = d_re * d_re + d_im * d_im
        t_re = d_re / den
        t_im = -d_im / den
        p_re = np.float32(math.pi) * t_re
        p_im = np.float32(math.pi) * t_im
        modulus = math.sqrt(p_re * p_re + p_im * p_im)
        s_re = math.sqrt(np.float32(0.5) * (modulus + p_re))
        s_im = math.copysign(math.sqrt(np.float32(0.5) * max(modulus - p_re, np.float32(0.0))), p_im)
        q_im = k_beta * t_im + k_gamma
        mag = math.exp(k_beta * t_re)
        e_re = mag * math.cos(q_im)
        e_im = mag * math.sin(q_im)
        v_re = s_re * e_re - s_im * e_im
        v_im = s_re * e_im + s_im * e_re
        total_re += MGBM_A32[n].real * v_re - MGBM_A32[n].imag * v_im
        total_im += MGBM_A32[n].real * v_im + MGBM_A32[n].imag * v_re
    return complex(total_re, total_im)


@numba.njit(cache=True, nogil=True)
def elevation_group_path(k, y, rm, inv_focus, height):
    """Group delay of the elevation factor at wavenumber k, as a path length (centred difference over
    +-2 % of k): where a narrow-band model must place the envelope of an off-plane echo."""
    dk = 0.02 * k
    hi = elevation_factor(k + dk, y, rm, inv_focus, height)
    lo = elevation_factor(k - dk, y, rm, inv_focus, height)
    return cmath.phase(hi * lo.conjugate()) / (2 * dk)


@numba.njit(cache=True, nogil=True, parallel=True)
def band_magnitudes(band_k, band_power, atten_np_m_k, ys, rs, inv_focus, height, out):
    """The elevation factor's magnitude over the echo's band, (sum_j w_j |E(k_j)|^4)^(1/4) (two-way
    energy), on the grid ys (Y,) x rs (R,) -> out (Y, R). The weights are the pulse's power spectrum at
    band_k after the two-way attenuation over 2 r (atten_np_m_k: Np per m per unit wavenumber), summing
    to 1: attenuation moves the echo's band down, where the elevation factor differs."""
    for j in range(rs.shape[0]):
        total = 0.0
        for n in range(band_k.shape[0]):
            total += band_power[n] * math.exp(-4 * atten_np_m_k * band_k[n] * rs[j])
        for i in numba.prange(ys.shape[0]):
            energy = 0.0
            for n in range(band_k.shape[0]):
                a = abs(elevation_factor(band_k[n], ys[i], rs[j], inv_focus, height))
                energy += band_power[n] * math.exp(-4 * atten_np_m_k * band_k[n] * rs[j]) * a * a * a * a
            out[i, j] = (energy / total) ** 0.25


@numba.njit(cache=True, nogil=True)
def band_elevation_factor(k, y, rm, inv_focus, height, table, dy, r0, dr):
    """The elevation factor a narrow-band model uses: its phase at k, its magnitude over the pulse's band
    (bilinear in `table`, band_magnitudes on |y| = n dy, r = r0 + m dr). In the elevation near field |E|
    varies fast with frequency, and its value at fc alone is off by several dB."""
    e = elevation_factor(k, y, rm, inv_focus, height)
    u = min(max(abs(y) / dy, 0.0), table.shape[0] - 1.000001)
    v = min(max((rm - r0) / dr, 0.0), table.shape[1] - 1.000001)
    iu, iv = int(u), int(v)
    fu, fv = u - iu, v - iv
    m = ((1 - fu) * ((1 - fv) * table[iu, iv] + fv * table[iu, iv + 1])
         + fu * ((1 - fv) * table[iu + 1, iv] + fv * table[iu + 1, iv + 1]))
    magnitude = abs(e)
    if magnitude == 0.0:
        return complex(m, 0.0)
    return e * (m / magnitude)


@numba.njit(cache=True, nogil=True, parallel=True)
def elevation_factors(k, y, rm, inv_focus, height, table, dy, r0, dr, out, group_path):
    """band_elevation_factor (and elevation_group_path) for y (N,) at distances rm (N, K) -> out,
    group_path (N, K)."""
    for i in numba.prange(rm.shape[0]):
        for j in range(rm.shape[1]):
            out[i, j] = band_elevation_factor(k, y[i], rm[i, j], inv_focus, height, table, dy, r0, dr)
            group_path[i, j] = elevation_group_path(k, y[i], rm[i, j], inv_focus, height)


@numba.njit(cache=True, nogil=True)
def sub_element_geometry(px, py, pz, x_el, sub_offset, k_center, seg_length, small_distance, spreading_power,
                         e_lo, e_hi, r_out, amp_out):
    """Distance and amplitude factor (soft-baffle obliquity x centre-frequency directivity / r^p) of one
    point to the sub-elements of elements e_lo <= e < e_hi. x_el (E,), sub_offset (M,); outputs (E, M).
    Distances below `small_distance` are clamped (the far-field model is singular there)."""
    for e in range(e_lo, e_hi):
        for m in range(sub_offset.shape[0]):
            dx = px - (x_el[e] + sub_offset[m])
            d_xz = math.sqrt(dx * dx + pz * pz)
            r = math.sqrt(d_xz * d_xz + py * py)
            if r < small_distance:
                r = small_distance
            theta = math.asin(min(1.0, (dx + EPS32) / (d_xz + EPS32)))
            obliquity = math.cos(theta) if abs(theta) < math.pi / 2 else EPS32
            u = abs(k_center * seg_length / 2 * math.sin(theta)) + EPS16
            directivity = math.sin(u) / u
            r_out[e, m] = r
            amp_out[e, m] = obliquity * directivity / r ** spreading_power
