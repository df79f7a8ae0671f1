"""Numba kernels of the SIMUS reference model: element-to-scatterer geometry, and the recursive product over
frequency that gives the one-way element responses (see `reference.py`). Deterministic like all imaging
kernels: one thread per output value, fixed summation order."""
from __future__ import annotations

import cmath
import math

import numba
import numpy as np

from .transducer_kernels import elevation_factor, sub_element_geometry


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
def propagation_factor(r, amp, f, atten_np_m_hz, c, with_amplitude, out):
    """out = exp((-a f + i k) r), k = 2 pi f / c, times amp when `with_amplitude`: the recursive product's
    start (state, at the first frequency) or its per-step factor (f = the frequency step, no amplitude).
    r, amp: (N, E, M); out: (N, M, E)."""
    n_scat, n_el, n_sub = r.shape
    k = 2 * math.pi * f / c
    for i in range(n_scat):
        for m in range(n_sub):
            for e in range(n_el):
                d = r[i, e, m]
                value = cmath.exp((-atten_np_m_hz * f + 1j * k) * d)
                out[i, m, e] = amp[i, e, m] * value if with_amplitude else value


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
    n_freq = frac.shape[0]
    running = np.empty(n_el, state.dtype)
    for i in range(n_scat):
        # One scatterer's state is carried through every frequency of the block before the next: it stays in
        # cache, where frequency-outermost re-read the whole block's state and step at every frequency.
        for m in range(n_sub):
            for e in range(n_el):
                running[e] = state[i, m, e]
            for k in range(n_freq):
                # elements innermost: independent complex multiplies the compiler vectorises. The first
                # sub-element writes and the rest add, so the block is never zeroed first (measured: zeroing
                # it costs 1-18 % of a call, 512 scatterers x 57 frequencies, with the same bits).
                if m == 0:
                    for e in range(n_el):
                        out[k, i, e] = running[e]
                        running[e] *= step[i, m, e]
                else:
                    for e in range(n_el):
                        out[k, i, e] += running[e]
                        running[e] *= step[i, m, e]
            for e in range(n_el):
                state[i, m, e] = running[e]
        for k in range(n_freq):
            t = frac[k]
            for e in range(n_el):
                out[k, i, e] *= gain_lo[i, e] + t * (gain_hi[i, e] - gain_lo[i, e])
