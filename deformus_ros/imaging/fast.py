"""The narrow-band fast model: I/Q of every element for every transmit, from weights at fc.

Transmit: each plane wave by stationary phase over the continuous aperture (Fresnel edges), which leaves out
the array's grating lobes; receive: SIMUS's element response at fc for the elements the f-number aperture
can use. Off-plane echoes are placed at the elevation factor's group delay. Echo impulses are deposited
(4-point Lagrange) and convolved with the two-way baseband pulse, shaped by the attenuation of the path
length (pulses 15 mm apart, blended).
"""
from __future__ import annotations

import functools
import math

import numpy as np
import scipy.fft

from . import fast_kernels as kern
from .grid import Grid
from .transducer import Transducer, band_table, pulse_support, worker_threads
from .transducer_kernels import elevation_factors

FAST_PULSE_TAIL = 1e-3  # the fast preset truncates its pulse at -60 dB (the image shows 40 dB)
FAST_PATH_BIN_M = 15e-3  # path-length spacing of the fast preset's attenuation-shaped pulses
FAST_APERTURE_MARGIN_M = 0.5e-3  # receive elements kept beyond the f-number aperture (fast preset)


def coupled_runs(coupled: np.ndarray) -> list[tuple[int, int]]:
    """The coupled parts of the aperture as (first, last) element indices of each contiguous run."""
    padded = np.concatenate([[0.0], coupled, [0.0]])
    edges = np.flatnonzero(np.diff(padded != 0))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2])]


def narrow_band_table(xd: Transducer, pos, angles):
    """The band-magnitude table (see `band_table`) covering every transmit and receive path of `pos`."""
    half_array = (xd.element_x[-1] - xd.element_x[0]) / 2 + xd.element_width
    farthest = np.hypot(np.hypot(pos[:, 2], pos[:, 1]), np.abs(pos[:, 0]) + half_array)
    return band_table(xd, float(np.max(np.abs(pos[:, 1]))), float(np.max(farthest) / np.min(np.cos(angles))))


def run_edges(xd: Transducer, runs):
    """The aperture edges of each coupled run: pitch / 2 beyond its end elements."""
    lo = np.array([xd.element_x[first] - xd.pitch / 2 for first, _ in runs], float)
    hi = np.array([xd.element_x[last] + xd.pitch / 2 for _, last in runs], float)
    return lo, hi


def plane_wave_transmit(xd: Transducer, pos, angles, elevation: bool, runs, band):
    """Narrow-band transmit field at fc of each steered plane wave at each scatterer, by stationary phase
    over the coupled parts of the aperture (`runs`, see `coupled_runs`): sum_e P_ie exp(i k c delay_e) ~
    (1/pitch) P(x*) sqrt(pi / phi'') sum_runs F(u_a, u_b) exp(i phi*), x* the element the front comes from,
    F the Fresnel integral across a run's edges (1 + i inside its insonified zone, a taper and the edge
    wave outside it). `band`: `narrow_band_table` of these points. Returns the field (N, A) and the first
    arrival over the runs (N, A)."""
    k = 2 * np.pi * xd.fc / xd.c
    depth = np.maximum(np.hypot(pos[:, 2], pos[:, 1]), xd.small_distance)  # 3-D path in the x-z plane
    sines, cosines = np.sin(angles), np.cos(angles)
    offsets = xd.steering_origin_m(sines)
    sub_arrays = np.mean(np.cos(k * xd.sub_offset[:, None] * sines[None, :]), axis=0)
    runs = runs or [(0, len(xd.element_x) - 1)]
    field = np.empty((len(pos), len(angles)), np.complex128)
    arrival = np.empty(field.shape)
    kern.plane_wave_fields(pos[:, 0].copy(), depth, sines, cosines, offsets, sub_arrays, k, xd.pitch,
                           xd.seg_length, 1.0 if elevation else 0.5, xd.atten_np_m_hz * xd.fc, xd.c,
                           *run_edges(xd, runs), np.array([xd.element_x[first] for first, _ in runs], float),
                           np.array([xd.element_x[last] for _, last in runs], float), field, arrival)
    if elevation:
        # the path depends on |angle| only: a symmetric steering range needs half the evaluations
        unique_cosines, which = np.unique(cosines, return_inverse=True)
        factor = np.empty((len(pos), len(unique_cosines)), np.complex128)
        group_path = np.empty(factor.shape)
        elevation_factors(k, pos[:, 1].copy(), depth[:, None] / unique_cosines[None, :], xd.inv_focus,
                          xd.height, *band, factor, group_path)
        field *= factor[:, which]
        arrival += group_path[:, which] / xd.c
    return field, arrival


@functools.lru_cache(maxsize=8)
def _pulse_spectra(xd: Transducer, n_fft: int, paths: tuple):
    """Spectra (len(paths), n_fft) of the baseband two-way pulse after each path length's attenuation
    (relative to fc), for circular convolution at fs; the pulse is centred on sample 0."""
    f_base = np.fft.fftfreq(n_fft, 1 / xd.fs)  # baseband frequency f - fc of each bin
    f = f_base + xd.fc
    valid = (f > 0) & (f < 2 * xd.fc)
    out = np.zeros((len(paths), n_fft), np.complex64)
    for b, path in enumerate(paths):
        w = xd.pulse_spectrum(f) * xd.probe_spectrum(f) ** 2 * np.exp(-xd.atten_np_m_hz * (f - xd.fc) * path)
        # h(t) = 2 int conj(W) H e^{i 2 pi (f - fc) t} df; the DFT of its samples at fs is fs times that
        out[b] = np.where(valid, 2 * xd.fs * np.conj(w) * xd.demodulation_gain(f), 0)
    return out


def fast_iq(xd: Transducer, pos, rc, angles, grid: Grid, elevation: bool, f_number: float, coupled):
    """Baseband I/Q (E, A, T) on the grid's time window; coupled (E,) 1/0 per element (see
    `reference_spectra`)."""
    n, n_el, n_ang = len(pos), len(xd.element_x), len(angles)
    runs = coupled_runs(coupled)
    # sorted by x, each element's scatterers lie in one contiguous, cache-friendly range
    order = np.argsort(pos[:, 0], kind="stable")
    pos, rc = pos[order], rc[order]
    # receive elements any pixel near the scatterer can use (f-number aperture, plus a margin)
    reach = (pos[:, 2] / (2 * f_number) if f_number > 0 else np.full(n, np.inf)) + FAST_APERTURE_MARGIN_M
    e_lo, e_hi = xd.elements_within(pos[:, 0], reach)
    # Only the scatterers a coupled element in that aperture hears are sent their transmit field and
    # deposited: the rest add nothing (in order, so the sums stay bit-identical; the band table still spans
    # them all). None heard (no scatterer, no coupled element): silence.
    coupled_before = np.concatenate([[0], np.cumsum(np.asarray(coupled) != 0)])
    heard = coupled_before[e_hi] > coupled_before[e_lo]
    if not heard.any():
        return np.zeros((n_el, n_ang, grid.n_samples), np.complex64)
    band = narrow_band_table(xd, pos, angles)
    pos, rc, reach, e_lo, e_hi = pos[heard], rc[heard], reach[heard], e_lo[heard], e_hi[heard]
    widest = float(np.max(reach))
    first = np.searchsorted(pos[:, 0], xd.element_x - widest, side="left").astype(np.int64)
    last = np.searchsorted(pos[:, 0], xd.element_x + widest, side="right").astype(np.int64)
    tx_weight, tx_delay = plane_wave_transmit(xd, pos, angles, elevation, runs, band)
    tx_weight *= np.where(pos[:, 2] >= 0, rc, 0.0)[:, None] * (1.0 if elevation else xd.element_width)

    # impulses on a padded window (echoes just outside it still ring into it), then one FFT convolution per
    # attenuation path length; the results are blended by the path length each output time corresponds to
    pad = int(math.ceil(pulse_support(xd, FAST_PULSE_TAIL) * xd.fs)) + 2
    n_fft = scipy.fft.next_fast_len(grid.n_samples + 2 * pad)
    t0 = grid.t_first - pad / xd.fs
    buf = np.zeros((n_el, n_ang, n_fft), np.complex64)
    kern.receive_and_deposit(buf, (tx_delay - t0) * xd.fs, tx_weight.astype(np.complex64), xd.fs / xd.c, pos,
                             e_lo, e_hi, first, last,
                             xd.element_x, np.flatnonzero(coupled).astype(np.int64),
                             xd.sub_offset, 2 * np.pi * xd.fc / xd.c,
                             xd.seg_length, xd.small_distance, 1.0 if elevation else 0.5,
                             xd.atten_np_m_hz * xd.fc, elevation, xd.inv_focus, xd.height,
                             *band)
    # the elements outside the coupled span received nothing: their I/Q stays zero (a view, not a copy)
    live = slice(runs[0][0], runs[-1][1] + 1)
    spectrum = scipy.fft.fft(buf[live], axis=-1, workers=worker_threads())
    t = grid.t_first + np.arange(grid.n_samples) / xd.fs
    # path length ~ c t less half the largest steering delay (the front leaves the array over that time)
    path_of_t = np.maximum(0.0, xd.c * (t - 0.5 * float(xd.plane_wave_delays(angles).max())))
    n_bins = int(math.ceil(path_of_t.max() / FAST_PATH_BIN_M)) + 1 if xd.atten_np_m_hz > 0 else 1
    pulses = _pulse_spectra(xd, n_fft, tuple(b * FAST_PATH_BIN_M for b in range(n_bins)))
    # without attenuation one pulse serves every path length
    blend = (np.clip(1 - np.abs(path_of_t[None, :] / FAST_PATH_BIN_M - np.arange(n_bins)[:, None]), 0, 1)
             if n_bins > 1 else np.ones((1, grid.n_samples)))
    iq = np.zeros((n_el, n_ang, grid.n_samples), np.complex64)
    for b in range(n_bins):
        if not np.any(blend[b]):
            continue
        conv = scipy.fft.ifft(spectrum * pulses[b], axis=-1, workers=worker_threads())[..., pad: pad + grid.n_samples]
        iq[live] += conv * blend[b].astype(np.float32) if n_bins > 1 else conv
    return iq
