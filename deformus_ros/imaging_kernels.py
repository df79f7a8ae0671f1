"""Numba kernels of stage D (imaging). The physics and its conventions are described in `imaging.py`.

Every kernel writes each output value from one thread and sums it in a fixed order, so results are
bit-identical from run to run. Kernels take arrays and scalars only, in the loop structure a CUDA port would
keep (one GPU thread per output value), so a GPU backend can replace them without a second physics model.
"""
from __future__ import annotations

import cmath
import math

import numba
import numpy as np

# Multi-Gaussian beam model of a rectangular elevation aperture (4 terms, the SIMUS/PFIELD choice):
# rect(y / H) ~= sum_n A_n exp(-B_n y^2 / H^2).
MGBM_A = np.array([0.187 + 0.275j, 0.288 - 1.954j, 0.187 - 0.275j, 0.288 + 1.954j])
MGBM_B = np.array([4.558 - 25.59j, 8.598 - 7.924j, 4.558 + 25.59j, 8.598 + 7.924j])
EPS32 = 1.1921e-07  # float32 epsilon, as SIMUS uses it in the angle and obliquity terms
EPS16 = 1e-16


MGBM_A32 = MGBM_A.astype(np.complex64)
MGBM_B32 = MGBM_B.astype(np.complex64)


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
def elevation_factors(k, y, rm, inv_focus, height, out, group_path):
    """elevation_factor (and elevation_group_path) for y (N,) at distances rm (N, K) -> out, group_path
    (N, K)."""
    for i in numba.prange(rm.shape[0]):
        for j in range(rm.shape[1]):
            out[i, j] = elevation_factor(k, y[i], rm[i, j], inv_focus, height)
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


@numba.njit(cache=True, nogil=True, parallel=True)
def scatterer_geometry(pos, x_el, sub_offset, k_center, seg_length, small_distance, spreading_power, r, amp, rm):
    """sub_element_geometry for every scatterer: pos (N, 3) -> r, amp (N, E, M), rm (N, E) mean distance."""
    for i in numba.prange(pos.shape[0]):
        sub_element_geometry(pos[i, 0], pos[i, 1], pos[i, 2], x_el, sub_offset, k_center, seg_length,
                             small_distance, spreading_power, 0, x_el.shape[0], r[i], amp[i])
        for e in range(x_el.shape[0]):
            s = 0.0
            for m in range(sub_offset.shape[0]):
                s += r[i, e, m]
            rm[i, e] = s / sub_offset.shape[0]


@numba.njit(cache=True, nogil=True)
def propagation_state(r, amp, f0, df, atten_np_m_hz, c, state, step):
    """Start of the recursive product over frequency: state = amp exp((-a f0 + i k0) r) and its
    per-frequency-step factor step = exp((-a df + i dk) r). r, amp: (N, E, M); state, step: (N, M, E)."""
    n_scat, n_el, n_sub = r.shape
    k0 = 2 * math.pi * f0 / c
    dk = 2 * math.pi * df / c
    for i in range(n_scat):
        for m in range(n_sub):
            for e in range(n_el):
                d = r[i, e, m]
                state[i, m, e] = amp[i, e, m] * cmath.exp((-atten_np_m_hz * f0 + 1j * k0) * d)
                step[i, m, e] = cmath.exp((-atten_np_m_hz * df + 1j * dk) * d)


@numba.njit(cache=True, nogil=True)
def elevation_gains(y, rm, k, inv_focus, height, n_sub, elevation, out):
    """Sub-element average weight 1 / M times the elevation factor at wavenumber k: out (N, E)."""
    for i in range(rm.shape[0]):
        for e in range(rm.shape[1]):
            g = (1.0 + 0j) / n_sub
            if elevation:
                g = g * elevation_factor(k, y[i], rm[i, e], inv_focus, height)
            out[i, e] = g


@numba.njit(cache=True, nogil=True)
def advance_element_spectra(state, step, gain_lo, gain_hi, frac, out):
    """One-way element responses for len(frac) consecutive frequencies: out[k, i, e] = g sum_m state[i, m, e],
    g = gain_lo + frac[k] (gain_hi - gain_lo) (the elevation factor, linear between its update frequencies),
    then state *= step (advanced in place, so that the next block continues from it)."""
    n_scat, n_sub, n_el = state.shape
    for k in range(frac.shape[0]):
        t = frac[k]
        for i in range(n_scat):
            for e in range(n_el):
                out[k, i, e] = 0
            for m in range(n_sub):
                # elements innermost: independent complex multiplies the compiler vectorises
                for e in range(n_el):
                    out[k, i, e] += state[i, m, e]
                    state[i, m, e] *= step[i, m, e]
            for e in range(n_el):
                out[k, i, e] *= gain_lo[i, e] + t * (gain_hi[i, e] - gain_lo[i, e])


@numba.njit(cache=True, nogil=True, parallel=True)
def receive_responses(pos, x_el, sub_offset, k_center, seg_length, small_distance, spreading_power, atten_np_m,
                      elevation, inv_focus, height, e_lo, e_hi, resp, rm):
    """Narrow-band (fc) element responses of the fast preset, for elements e_lo[i] <= e < e_hi[i] only (the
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
                s *= elevation_factor(k_center, pos[i, 1], rmean, inv_focus, height)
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


@numba.njit(cache=True, nogil=True, parallel=True)
def delay_and_sum(iq, t0, fs, inv_c, x_px, z_px, x_el, tx_delay, tx_rotation, half_aperture, hann, wc, out):
    """Coherently compounded delay-and-sum of baseband (I/Q) signals with linear interpolation, as pymust
    DASMTX does for each transmit: out[row, col] = sum_a sum_e w_e exp(i wc tau) IQ_ae(tau),
    tau = tx_delay[a, row, col] + |pixel - element| / c.

    iq (E, A, T) sampled at t0 + n / fs (element-major: one element's transmits stay in cache);
    tx_rotation = exp(i wc tx_delay), precomputed per grid so that the inner loop needs no complex
    exponential; half_aperture (H,) receive half-width per row (inf = all elements); hann: Hann weights
    across the aperture instead of pymust's rectangle. Parallel over columns, one pixel per thread.
    """
    n_el, n_ang, n_t = iq.shape
    n_rows = z_px.shape[0]
    last = n_t - 2
    for col in numba.prange(x_px.shape[0]):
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


@numba.njit(cache=True, nogil=True)
def bin_on_psf_grids(u, v, kz, weight, grids):
    """Split each scatterer's complex weight between the two PSF depths around it (kz: fractional index)
    and the four pixels around (u, v), accumulating into grids (K, H, W). Serial: a fixed summation order
    keeps frames bit-identical."""
    n_k = grids.shape[0]
    for i in range(u.shape[0]):
        iu, iv = int(math.floor(u[i])), int(math.floor(v[i]))
        fu, fv = u[i] - iu, v[i] - iv
        k_lo = min(int(math.floor(kz[i])), n_k - 1)
        fk = kz[i] - k_lo
        for k, wk in ((k_lo, 1.0 - fk), (k_lo + 1, fk)):
            if k >= n_k or wk == 0.0:
                continue
            w = weight[i] * wk
            grids[k, iu, iv] += w * (1 - fu) * (1 - fv)
            grids[k, iu, iv + 1] += w * (1 - fu) * fv
            grids[k, iu + 1, iv] += w * fu * (1 - fv)
            grids[k, iu + 1, iv + 1] += w * fu * fv
