"""The SIMUS reference model: received spectra by SIMUS's frequency-domain sum, and their I/Q or RF.

S_e(f) = probe(f) sum_i RC_i P_ie(f) * pulse(f) probe(f) sum_e' P_ie'(f) exp(i 2 pi f delay_e'), P the one-way
element response: each sub-element radiates in the x-z plane as a far-field strip (soft-baffle obliquity
cos(theta), directivity sinc(k w/2 sin(theta)) at fc), spreads as 1/r in 3-D (1/sqrt(r) in 2-D), and its
elevation aperture (height, focus) enters through the multi-Gaussian beam model.

Differences from pymust in how it is evaluated, none in the physics: the one-way element responses are
computed once per frame and shared by all transmits (two complex matrix products per frequency); the
frequency step comes from the shortest period whose time-aliases miss every sample the beamformer reads
(about half SIMUS's whole-trace step); frequencies are kept where the two-way spectrum is above -100 dB
(SIMUS: the one-way one); the elevation factor, which varies fast with frequency in the elevation near field,
is evaluated every 1 MHz and interpolated linearly (SIMUS holds it constant over blocks of 20 of its bins; the
interpolated form is closer to the continuous result); I/Q is synthesised from the spectra with rf2iq's
filter gain, on the time window the image reads only. pymust treats an all-zero y as 2-D; here
elevation=True always means 3-D. Per-transmit RF correlation to pymust simus ~0.999.
"""
from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy.fft

from . import reference_kernels as kern
from .grid import Grid, alias_free_period, echo_spans
from .transducer import Transducer, pulse_support, worker_threads

SPECTRUM_THRESHOLD_DB = -100.0  # frequencies kept: two-way pulse x probe^2 above this
ELEVATION_NODE_SPACING_HZ = 1.0e6  # elevation factor evaluated this far apart, interpolated in between
REFERENCE_TASKS = 4  # independent parts of the band in the reference sum (fixed: determinism)


def _geometry(xd: Transducer, pos: np.ndarray, element_x: np.ndarray, elevation: bool):
    n, n_el, n_sub = len(pos), len(element_x), len(xd.sub_offset)
    r = np.empty((n, n_el, n_sub))
    amp = np.empty((n, n_el, n_sub))
    rm = np.empty((n, n_el))
    kern.scatterer_geometry(pos, element_x, xd.sub_offset, 2 * np.pi * xd.fc / xd.c, xd.seg_length,
                            xd.small_distance, 1.0 if elevation else 0.5, r, amp, rm)
    return r, amp, rm


def reference_spectra(xd: Transducer, pos: np.ndarray, rc: np.ndarray, angles, period_s: float,
                      elevation: bool, coupled: np.ndarray, block: int = 512):
    """SIMUS received spectra S[k, l, a] of the coupled elements live[l] at f_k = k df (df = fs / n_fft, the
    FFT length covering `period_s`), for the frequencies SIMUS keeps. coupled (E,): 1 for an element coupled
    to the tissue, 0 for one that neither transmits nor receives (its spectrum is zero). Returns (k_first, S,
    live, n_fft); S includes SIMUS's integration factor (df, times the element width in 2-D)."""
    n_fft = scipy.fft.next_fast_len(int(math.ceil(period_s * xd.fs)))
    df = xd.fs / n_fft
    f_all = np.arange(int(2 * xd.fc / df) + 1) * df
    # SIMUS thresholds the one-way spectrum; what reaches the RF is the two-way one, so thresholding that
    # drops only components below -100 dB of the RF (and 15 % of the frequencies)
    gain = np.abs(xd.pulse_spectrum(f_all) * xd.probe_spectrum(f_all) ** 2)
    keep = np.nonzero(20 * np.log10(1e-200 + gain / gain.max()) > SPECTRUM_THRESHOLD_DB)[0]
    k_first, n_freq = int(keep[0]), int(keep[-1] - keep[0] + 1)
    f = f_all[k_first: k_first + n_freq]
    n_ang = len(angles)
    # An uncoupled element neither transmits nor receives: its transmit apodisation and receive gain are
    # zero, so the sum runs over the coupled elements only (the paper's 30 deg tilted probe couples a tenth
    # to a fifth of them).
    live = np.flatnonzero(coupled)
    spectra = np.zeros((n_freq, len(live), n_ang), np.complex64)
    if len(pos) == 0 or len(live) == 0:
        return k_first, spectra, live, n_fft

    r, amp, rm = _geometry(xd, pos, np.ascontiguousarray(xd.element_x[live]), elevation)
    delays = xd.plane_wave_delays(angles)[:, live]  # (A, L)
    steering = np.exp(1j * 2 * np.pi * f[:, None, None] * delays.T[None]).astype(np.complex64)  # (F, L, A)
    transmit_gain = (xd.pulse_spectrum(f) * xd.probe_spectrum(f)).astype(np.complex64)
    receive_gain = (xd.probe_spectrum(f) * df * (1.0 if elevation else xd.element_width)).astype(np.complex64)
    # points behind the array get no transmitted pressure (SIMUS isOUT)
    weight = np.where(pos[:, 2] >= 0, rc, 0.0).astype(np.complex64)
    y = pos[:, 1].copy()
    n_scat, n_sub, n_el = len(pos), len(xd.sub_offset), len(live)
    step = np.empty((n_scat, n_sub, n_el), np.complex64)
    kern.propagation_factor(r, amp, df, xd.atten_np_m_hz, xd.c, False, step)

    # The elevation factor is evaluated at evenly spread frequencies and interpolated linearly in between
    # (SIMUS holds it constant instead, with more updates); the band is cut into REFERENCE_TASKS contiguous
    # parts, each advanced by its own recursive product. The cut does not depend on the thread count, so
    # the result is the same bit for bit on any machine.
    n_nodes = max(3, int(np.round(n_freq * df / ELEVATION_NODE_SPACING_HZ)) + 1) if elevation else 2
    nodes = np.unique(np.round(np.linspace(0, n_freq - 1, n_nodes)).astype(int))
    # block j covers [nodes[j], nodes[j + 1]) and uses the factor at both ends; the last one includes its end
    blocks = [(int(lo), int(hi) + (1 if j == len(nodes) - 2 else 0))
              for j, (lo, hi) in enumerate(zip(nodes[:-1], nodes[1:]))]
    tasks = [part for part in np.array_split(np.arange(len(blocks)), REFERENCE_TASKS) if len(part)]

    def gains(k):
        g = np.empty((n_scat, n_el), np.complex64)
        kern.elevation_gains(y, rm, 2 * np.pi * f[k] / xd.c, xd.inv_focus, xd.height, n_sub,
                             elevation, g)
        return g

    def run(block_ids):
        k_start = blocks[block_ids[0]][0]
        state = np.empty((n_scat, n_sub, n_el), np.complex64)
        kern.propagation_factor(r, amp, f[k_start], xd.atten_np_m_hz, xd.c, True, state)
        gain_hi = gains(k_start)
        for j in block_ids:
            k0, k1 = blocks[j]
            node_lo, node_hi = nodes[j], nodes[j + 1]
            gain_lo, gain_hi = gain_hi, gains(node_hi)
            frac = ((np.arange(k0, k1) - node_lo) / (node_hi - node_lo)).astype(np.float32)
            for b0 in range(0, n_scat, block):
                b1 = min(n_scat, b0 + block)
                resp = np.empty((k1 - k0, b1 - b0, n_el), np.complex64)
                kern.advance_element_spectra(state[b0:b1], step[b0:b1], gain_lo[b0:b1], gain_hi[b0:b1], frac,
                                             resp)
                field = resp @ steering[k0:k1]  # (nk, nb, A): transmitted pressure at each scatterer
                field *= transmit_gain[k0:k1, None, None] * weight[None, b0:b1, None]
                spectra[k0:k1] += np.swapaxes(resp, 1, 2) @ field
            spectra[k0:k1] *= receive_gain[k0:k1, None, None]

    with ThreadPoolExecutor(worker_threads()) as pool:
        for fut in [pool.submit(run, part) for part in tasks]:
            fut.result()
    return k_first, spectra, live, n_fft


def spectra_to_time(xd: Transducer, k_first, spectra, n_fft, t_first, n_samples, baseband: bool):
    """Analytic signals (or baseband I/Q through the demodulation filter) on t_first + n / fs, from spectra
    on f_k = k fs / n_fft. Returns (E, A, T) complex64 (the beamformer's element-major layout)."""
    n_freq = spectra.shape[0]
    f = (k_first + np.arange(n_freq)) * xd.fs / n_fft
    scale = 2 * np.exp(1j * 2 * np.pi * f * t_first)
    if baseband:
        scale = scale * xd.demodulation_gain(f)
    buf = np.zeros((n_fft, spectra.shape[1], spectra.shape[2]), np.complex64)
    buf[k_first: k_first + n_freq] = np.conj(spectra) * scale[:, None, None].astype(np.complex64)
    sig = scipy.fft.ifft(buf, axis=0, workers=worker_threads())[:n_samples] * n_fft
    if baseband:
        t = t_first + np.arange(n_samples) / xd.fs
        sig *= np.exp(-1j * 2 * np.pi * xd.fc * t)[:, None, None]
    return np.ascontiguousarray(np.transpose(sig, (1, 2, 0))).astype(np.complex64)


def reference_signals(xd: Transducer, pos, rc, angles, elevation: bool, coupled, t_first: float,
                      n_samples: int | None, baseband: bool) -> np.ndarray:
    """Reference-model signals (E, A, T) on t_first + n / fs: RF (real part) or baseband I/Q.
    n_samples=None: up to the last echo."""
    if n_samples is None:
        n_samples = int(math.ceil((echo_spans(xd, pos, angles)[0].max() + pulse_support(xd) - t_first) * xd.fs))
    n_el = len(xd.element_x)
    t_last = t_first + n_samples / xd.fs
    period = alias_free_period(xd, pos, angles, np.full(n_el, t_first), np.full(n_el, t_last))
    return _element_signals(xd, pos, rc, angles, period, elevation, coupled, t_first, n_samples, baseband)


def reference_iq(xd: Transducer, pos, rc, angles, grid: Grid, elevation: bool, coupled) -> np.ndarray:
    """Baseband I/Q (E, A, T) on the grid's time window (the per-element read windows set the period)."""
    n_el, n_ang = len(xd.element_x), len(angles)
    if len(pos) == 0:
        return np.zeros((n_el, n_ang, grid.n_samples), np.complex64)
    period = alias_free_period(xd, pos, angles, grid.read_first, grid.read_last)
    return _element_signals(xd, pos, rc, angles, period, elevation, coupled, grid.t_first, grid.n_samples,
                            baseband=True)


def _element_signals(xd: Transducer, pos, rc, angles, period_s: float, elevation: bool, coupled, t_first: float,
                     n_samples: int, baseband: bool) -> np.ndarray:
    """Every element's signals (E, A, T): the coupled elements' transformed to time, the others' zero."""
    k_first, spectra, live, n_fft = reference_spectra(xd, pos, rc, angles, period_s, elevation, coupled)
    signals = np.zeros((len(xd.element_x), len(angles), n_samples), np.complex64)
    if len(live):
        signals[live] = spectra_to_time(xd, k_first, spectra, n_fft, t_first, n_samples, baseband)
    return signals
