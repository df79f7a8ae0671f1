"""Numba kernel of the narrow-band fast model: receive element responses at fc and the deposit of echo
impulses (see `fast.py`). Deterministic like all imaging kernels: one thread per output value, fixed
summation order."""
from __future__ import annotations

import cmath
import math

import numba
import numpy as np
import scipy.special

from .grid_kernels import first_arrival_path
from .transducer_kernels import band_elevation_factor, sub_element_geometry


@numba.njit(cache=True, nogil=True, parallel=True)
def receive_and_deposit(buf, tx_samples, tx_weight, samples_per_m, pos, e_lo, e_hi, first, last, x_el,
                        receiving, sub_offset, k_center, seg_length, small_distance, spreading_power, atten_np_m,
                        elevation, inv_focus, height, table, dy, r0, dr):
    """Echo impulses of every scatterer i on every receive element e_lo[i] <= e < e_hi[i] (the aperture that
    can reach the image), deposited into buf (E, A, T) with 4-point Lagrange weights, so that a later
    convolution with the pulse interpolates them at the fractional delay.

    The receive response is SIMUS's at fc: the sub-elements' mean of obliquity x directivity x
    exp((-atten + i k) r) / r^p, times the elevation factor (band magnitude, phase at fc), whose group
    delay places the echo; only the elements `receiving` (the coupled ones) receive. The impulse is
    conj(tx_weight[i, a] response) at tx_samples[i, a] + receive path x samples_per_m (in samples of buf).
    The deposit runs in single precision, as buf holds it.

    Scatterers are sorted by x; element e visits only first[e] <= i < last[e], those within the widest
    aperture of it. Parallel over the receiving elements, not the whole array, so that a tilted probe's few
    coupled elements keep every thread busy: each thread owns buf[e] and adds scatterers in index order."""
    n_el, n_ang, n_t = buf.shape
    n_sub = sub_offset.shape[0]
    one, two, sixth, half = np.float32(1.0), np.float32(2.0), np.float32(1.0 / 6.0), np.float32(0.5)
    for j in numba.prange(receiving.shape[0]):
        e = receiving[j]
        r = np.empty((n_el, n_sub))
        amp = np.empty((n_el, n_sub))
        for i in range(first[e], last[e]):
            if not (e_lo[i] <= e < e_hi[i]):
                continue
            sub_element_geometry(pos[i, 0], pos[i, 1], pos[i, 2], x_el, sub_offset, k_center, seg_length,
                                 small_distance, spreading_power, e, e + 1, r, amp)
            response = 0j
            path = 0.0
            for m in range(n_sub):
                response += amp[e, m] * cmath.exp((-atten_np_m + 1j * k_center) * r[e, m])
                path += r[e, m]
            path /= n_sub
            response *= 1.0 / n_sub
            if elevation:
                factor, group_path = band_elevation_factor(k_center, pos[i, 1], path, inv_focus, height, table,
                                                           dy, r0, dr)
                response *= factor
                path += group_path
            rx_samples = path * samples_per_m
            resp_re, resp_im = np.float32(response.real), np.float32(response.imag)
            for a in range(n_ang):
                where = tx_samples[i, a] + rx_samples
                n0 = int(where)  # floor for where >= 0; anything below 1 is skipped either way
                if n0 < 1 or n0 > n_t - 3:
                    continue
                u = np.float32(where - n0)
                tx = tx_weight[i, a]
                w_re = resp_re * tx.real - resp_im * tx.imag  # conj(response x tx)
                w_im = -(resp_re * tx.imag + resp_im * tx.real)
                before, after, after2 = u + one, u - one, u - two
                lagrange0 = -u * after * after2 * sixth
                lagrange1 = before * after * after2 * half
                lagrange2 = -before * u * after2 * half
                lagrange3 = before * u * after * sixth
                row = buf[e, a]
                row[n0 - 1] += complex(w_re * lagrange0, w_im * lagrange0)
                row[n0] += complex(w_re * lagrange1, w_im * lagrange1)
                row[n0 + 1] += complex(w_re * lagrange2, w_im * lagrange2)
                row[n0 + 2] += complex(w_re * lagrange3, w_im * lagrange3)


FRESNEL_TABLE_LIMIT = 3.0  # |x| below it: the table; above it: the asymptotic expansion (error < 1e-7)
FRESNEL_TABLE_STEP = 1.0 / 128
_FRESNEL_NODES = np.arange(0.0, FRESNEL_TABLE_LIMIT + 2 * FRESNEL_TABLE_STEP, FRESNEL_TABLE_STEP)
FRESNEL_S, FRESNEL_C = scipy.special.fresnel(_FRESNEL_NODES)
# d/dx (C + i S) = exp(i pi x^2 / 2), exact
FRESNEL_C_SLOPE, FRESNEL_S_SLOPE = np.cos(0.5 * np.pi * _FRESNEL_NODES ** 2), np.sin(0.5 * np.pi * _FRESNEL_NODES ** 2)
_FRESNEL_LAST_NODE = len(_FRESNEL_NODES) - 2
# exp(2 pi i p) at p = j / TURN_STEPS, times the rotation by the rest of p (a short series, error < 2e-15):
# cos and sin of a phase of many turns from its fractional part, 4-7x faster than libm's (which reduces
# the argument with care), and free of branches
TURN_STEPS = 1024
TURN_COS = np.cos(2 * np.pi * np.arange(TURN_STEPS + 1) / TURN_STEPS)
TURN_SIN = np.sin(2 * np.pi * np.arange(TURN_STEPS + 1) / TURN_STEPS)


@numba.njit(cache=True, nogil=True, inline="always")
def cos_sin_turns(turns):
    """cos and sin of 2 pi turns: the table node below its fractional part, rotated by the rest (at most
    2 pi / TURN_STEPS, where four terms of the series are exact)."""
    where = (turns - math.floor(turns)) * TURN_STEPS
    node = int(where)
    angle = (where - node) * (2.0 * math.pi / TURN_STEPS)
    angle2 = angle * angle
    cos_rest = 1.0 - angle2 * (0.5 - angle2 * (1.0 / 24.0))
    sin_rest = angle * (1.0 - angle2 * (1.0 / 6.0 - angle2 * (1.0 / 120.0)))
    return (TURN_COS[node] * cos_rest - TURN_SIN[node] * sin_rest,
            TURN_COS[node] * sin_rest + TURN_SIN[node] * cos_rest)


# error_model="numpy": without Python's zero-division checks (there is no division by zero here: |x| >= 3
# where it divides) the loop compiles to SIMD instructions, 1.6x faster on the preview's transmit shares
@numba.njit(cache=True, nogil=True, error_model="numpy")
def fresnel_integrals(x, out_c, out_s):
    """C(x) + i S(x), the Fresnel integrals int_0^x exp(i pi t^2 / 2) dt, of each x -> out_c, out_s; to
    about 1e-7 absolute.

    |x| < 3: cubic Hermite interpolation of scipy's values on a 1/128 grid, with the exact derivative
    (error < 4e-9); beyond: the asymptotic expansion C = 1/2 + f sin(pi x^2 / 2) - g cos(pi x^2 / 2),
    S = 1/2 - f cos(pi x^2 / 2) - g sin(pi x^2 / 2) (Abramowitz & Stegun 7.3.9, 7.3.10, 7.3.27, 7.3.28),
    f and g to eight terms, where they stop falling at |x| = 3 (the expansion's own error there, 8e-8;
    from |x| = 3.2 the ninth is below 2e-8). Odd in x. Both are evaluated for every x and one is kept:
    without branches the loop runs on vector instructions. Callers batch their arguments for it."""
    for j in range(x.shape[0]):
        ax = abs(x[j])
        sign = math.copysign(1.0, x[j])
        # the table, its argument clamped so that an x beyond it reads inside it too
        where = min(ax, FRESNEL_TABLE_LIMIT) / FRESNEL_TABLE_STEP
        node = min(int(where), _FRESNEL_LAST_NODE)
        t = where - node
        t2 = t * t
        t3 = t2 * t
        h_value0, h_value1 = 2 * t3 - 3 * t2 + 1, -2 * t3 + 3 * t2
        h_slope0, h_slope1 = (t3 - 2 * t2 + t) * FRESNEL_TABLE_STEP, (t3 - t2) * FRESNEL_TABLE_STEP
        table_c = (h_value0 * FRESNEL_C[node] + h_slope0 * FRESNEL_C_SLOPE[node]
                   + h_value1 * FRESNEL_C[node + 1] + h_slope1 * FRESNEL_C_SLOPE[node + 1])
        table_s = (h_value0 * FRESNEL_S[node] + h_slope0 * FRESNEL_S_SLOPE[node]
                   + h_value1 * FRESNEL_S[node + 1] + h_slope1 * FRESNEL_S_SLOPE[node + 1])
        # the expansion, its argument clamped to where it holds
        bx = max(ax, FRESNEL_TABLE_LIMIT)
        inv_w = 1.0 / (math.pi * bx * bx)  # the one division: 1 / (pi x) = x inv_w
        q = inv_w * inv_w
        # the terms' coefficients are (4n - 1)!! for f and (4n + 1)!! for g, alternating in sign
        f_sum = 1.0 + q * (-3.0 + q * (105.0 + q * (-10395.0 + q * (2027025.0 + q * (
            -654729075.0 + q * (316234143225.0 + q * -213458046676875.0))))))
        g_sum = 1.0 + q * (-15.0 + q * (945.0 + q * (-135135.0 + q * (34459425.0 + q * (
            -13749310575.0 + q * (7905853580625.0 + q * -6190283353629375.0))))))
        f = f_sum * bx * inv_w
        g = g_sum * bx * inv_w * inv_w
        cos_z, sin_z = cos_sin_turns(0.25 * bx * bx)  # z = pi x^2 / 2 = 2 pi (x^2 / 4)
        tabled = ax < FRESNEL_TABLE_LIMIT
        out_c[j] = sign * (table_c if tabled else 0.5 + f * sin_z - g * cos_z)
        out_s[j] = sign * (table_s if tabled else 0.5 - f * cos_z - g * sin_z)


@numba.njit(cache=True, nogil=True, parallel=True)
def plane_wave_fields(x, depth, sines, cosines, offsets, sub_arrays, k, pitch, seg_length, spreading_power,
                      atten_np_m, c, run_lo, run_hi, arrival_lo, arrival_hi, field, arrival):
    """The narrow-band transmit field of each steered plane wave at each point (see
    `fast.plane_wave_transmit`) -> field (N, A), and its first arrival -> arrival (N, A): the envelope of
    the wavelets of each coupled run arrival_lo[r]..arrival_hi[r] (element centres; the plane front inside
    the insonified zone, the edge's circular wave outside), the earliest over the runs. offsets (A,): the
    steering delay's origin times c; sub_arrays (A,): the sub-element factor of each transmit."""
    n_angles, n_runs = sines.shape[0], run_lo.shape[0]
    for i in numba.prange(x.shape[0]):
        d = depth[i]
        # the stationary-phase aperture factor of each wave: the Fresnel integrals across the edges of each
        # coupled run (1 + i well inside the insonified zone), its arguments batched per point
        edge_args = np.empty(2 * n_runs * n_angles)
        fresnel_c, fresnel_s = np.empty(edge_args.shape[0]), np.empty(edge_args.shape[0])
        for a in range(n_angles):
            foot = x[i] - d * sines[a] / cosines[a]
            scale = math.sqrt(k * cosines[a] ** 3 / d / math.pi)
            for r in range(n_runs):
                edge_args[2 * (a * n_runs + r)] = (run_lo[r] - foot) * scale
                edge_args[2 * (a * n_runs + r) + 1] = (run_hi[r] - foot) * scale
        fresnel_integrals(edge_args, fresnel_c, fresnel_s)
        for a in range(n_angles):
            s, co = sines[a], cosines[a]
            path = d / co
            curvature = k * co ** 3 / d  # phi'' of the phase along the aperture at the foot
            u = abs(k * seg_length / 2 * s) + 1e-16
            spreading = path if spreading_power == 1.0 else math.sqrt(path)
            element = co * math.sin(u) / u / spreading  # obliquity x directivity / spreading
            phase = k * (x[i] * s + d * co - offsets[a])
            aperture_c, aperture_s = 0.0, 0.0
            for r in range(n_runs):
                lo, hi = 2 * (a * n_runs + r), 2 * (a * n_runs + r) + 1
                aperture_c += fresnel_c[hi] - fresnel_c[lo]
                aperture_s += fresnel_s[hi] - fresnel_s[lo]
            field[i, a] = (element * sub_arrays[a] / pitch * math.sqrt(math.pi / curvature)
                           * complex(aperture_c, aperture_s)
                           * cmath.exp(complex(-atten_np_m * path, phase)))
            first = math.inf
            for r in range(arrival_lo.shape[0]):
                first = min(first, first_arrival_path(x[i], d, s, co, offsets[a], arrival_lo[r], arrival_hi[r]))
            arrival[i, a] = first / c
