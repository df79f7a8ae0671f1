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
def elevation_factor_and_slope(k, y, rm, inv_focus, height, slope):
    """Elevation radiation factor E of an element of height `height` focused at 1 / inv_focus, at wavenumber
    k, for a point at elevation y and distance rm (paraxial Fresnel integral, multi-Gaussian beam model):
    E = sum_n A_n sqrt(pi t_n) exp(k^2 beta2 t_n / 4 + k gamma), t_n = 1 / (k alpha + B_n / H^2),
    alpha = i (1/focus - 1/rm) / 2, gamma = i y^2 / (2 rm), beta2 = -(y / rm)^2; and, if `slope`, its
    derivative dE/dk in closed form (dt_n/dk = -alpha t_n^2), else 0.

    Written in float32 real arithmetic (3x faster than complex128 cmath; relative error < 2e-4): it is the
    reference preset's most frequent transcendental work.
    """
    k = np.float32(k)
    y = np.float32(y)
    inv_rm = np.float32(1.0) / np.float32(rm)
    half_alpha = np.float32(0.25) * (np.float32(inv_focus) - inv_rm)  # alpha / (2 i)
    k_alpha = np.float32(2.0) * k * half_alpha  # k alpha = i k_alpha
    gamma = np.float32(0.5) * y * y * inv_rm  # gamma / i
    k_gamma = k * gamma
    k_beta = np.float32(-0.25) * k * k * (y * inv_rm) ** 2  # k^2 beta2 / 4
    two_beta_k = np.float32(2.0) * k_beta / k  # d(k^2 beta2 / 4)/dk
    inv_h2 = np.float32(1.0) / np.float32(height * height)
    total_re = np.float32(0.0)
    total_im = np.float32(0.0)
    slope_re = np.float32(0.0)
    slope_im = np.float32(0.0)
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
        term_re = MGBM_A32[n].real * v_re - MGBM_A32[n].imag * v_im
        term_im = MGBM_A32[n].real * v_im + MGBM_A32[n].imag * v_re
        total_re += term_re
        total_im += term_im
        if slope:
            # d ln(term)/dk = -alpha t / 2 + (2 k beta2 / 4) t - (k^2 beta2 / 4) alpha t^2 + gamma
            a = np.float32(2.0) * half_alpha
            ln_re = two_beta_k * t_re + half_alpha * t_im + np.float32(2.0) * a * k_beta * t_re * t_im
            ln_im = (two_beta_k * t_im - half_alpha * t_re - a * k_beta * (t_re * t_re - t_im * t_im)
                     + gamma)
            slope_re += term_re * ln_re - term_im * ln_im
            slope_im += term_re * ln_im + term_im * ln_re
    return complex(total_re, total_im), complex(slope_re, slope_im)


@numba.njit(cache=True, nogil=True)
def elevation_factor(k, y, rm, inv_focus, height):
    """The elevation factor alone (see `elevation_factor_and_slope`)."""
    return elevation_factor_and_slope(k, y, rm, inv_focus, height, False)[0]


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
    (bilinear in `table`, band_magnitudes on |y| = n dy, r = r0 + m dr); and its group delay at k as a path
    length, d(phase)/dk: where a narrow-band model must place the envelope of an off-plane echo. In the
    elevation near field |E| varies fast with frequency, and its value at fc alone is off by several dB."""
    e, slope = elevation_factor_and_slope(k, y, rm, inv_focus, height, True)
    u = min(max(abs(y) / dy, 0.0), table.shape[0] - 1.000001)
    v = min(max((rm - r0) / dr, 0.0), table.shape[1] - 1.000001)
    iu, iv = int(u), int(v)
    fu, fv = u - iu, v - iv
    m = ((1 - fu) * ((1 - fv) * table[iu, iv] + fv * table[iu, iv + 1])
         + fu * ((1 - fv) * table[iu + 1, iv] + fv * table[iu + 1, iv + 1]))
    power = e.real * e.real + e.imag * e.imag
    if power == 0.0:
        return complex(m, 0.0), 0.0
    return e * (m / math.sqrt(power)), (slope * e.conjugate()).imag / power


@numba.njit(cache=True, nogil=True, parallel=True)
def elevation_factors(k, y, rm, inv_focus, height, table, dy, r0, dr, out, group_path):
    """band_elevation_factor for y (N,) at distances rm (N, K) -> out, group_path (N, K)."""
    for i in numba.prange(rm.shape[0]):
        for j in range(rm.shape[1]):
            out[i, j], group_path[i, j] = band_elevation_factor(k, y[i], rm[i, j], inv_focus, height, table,
                                                                dy, r0, dr)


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
            sin_theta = min(1.0, (dx + EPS32) / (d_xz + EPS32))  # the angle off the element's normal
            obliquity = math.sqrt(1.0 - sin_theta * sin_theta) if sin_theta < 1.0 else EPS32
            u = abs(k_center * seg_length / 2 * sin_theta) + EPS16
            directivity = math.sin(u) / u
            r_out[e, m] = r
            spreading = r if spreading_power == 1.0 else r ** spreading_power  # pow() is slow
            amp_out[e, m] = obliquity * directivity / spreading
