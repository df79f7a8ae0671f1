"""Stage D: plane-wave B-mode images from scatterers (SIMUS-class physics), in three accuracy presets.

Physics (SIMUS / PFIELD, Garcia): each element is split into M sub-elements (M = ceil(width / lambda_min));
a sub-element radiates in the x-z plane as a far-field strip (soft-baffle obliquity cos(theta), directivity
sinc(k w/2 sin(theta)) at fc), spreads as 1/r in 3-D (1/sqrt(r) in 2-D), and its elevation aperture (height,
focus) enters through the multi-Gaussian beam model. The pulse is a one-cycle windowed sine through the
probe's two-way response (generalised-normal window of the fractional bandwidth); attenuation is linear in
frequency (dB/cm/MHz). Received spectra: S_e(f) = probe(f) sum_i RC_i P_ie(f) * pulse(f) probe(f)
sum_e' P_ie'(f) exp(i 2 pi f delay_e'), P the one-way element response.

Image chain (pymust's plane-wave chain): per transmit, baseband I/Q (rf2iq: demodulation at fc, the 5th-order
Butterworth low-pass of half the bandwidth, applied zero-phase) -> delay-and-sum with linear interpolation
and a receive f-number (DASMTX) -> coherent sum over transmits -> |.| -> log compression (bmode).

Presets
- `reference`: the SIMUS frequency-domain sum with SIMUS's spectra, sub-elements, directivity, obliquity,
  spreading, attenuation and elevation model. Differences in how it is evaluated, none in the physics: the
  one-way element responses are computed once per frame and shared by all transmits (two complex matrix
  products per frequency); the frequency step comes from the shortest period whose time-aliases miss every
  sample the beamformer reads (about half SIMUS's whole-trace step); frequencies are kept where the two-way
  spectrum is above -100 dB (SIMUS: the one-way one); the elevation factor, which varies fast with frequency
  in the elevation near field, is evaluated every 1 MHz and interpolated linearly (SIMUS holds it constant
  over blocks of 20 of its bins; the interpolated form is closer to the continuous result); I/Q is
  synthesised from the spectra with rf2iq's filter gain, on the time window the image reads only.
  pymust treats an all-zero y as 2-D; here elevation=True always means 3-D.
  Per-transmit RF correlation to pymust simus ~0.999, compounded envelope (pymust's chain) ~0.9996.
- `fast`: narrow-band weights at fc. Transmit: each plane wave by stationary phase over the continuous
  aperture (Fresnel edges), which leaves out the array's grating lobes; receive: SIMUS's element response at
  fc for the elements the f-number aperture can use. Off-plane echoes are placed at the elevation factor's
  group delay. Echo impulses are deposited (4-point Lagrange) and convolved with the two-way baseband pulse,
  shaped by the attenuation of the path length (pulses 15 mm apart, blended). Envelope correlation to
  `reference` ~0.96 on the paper configuration, amplitude ~0.7 of it.
- `preview`: the compounded point-spread function of the fast model at 8 depths (per run), convolved (FFT)
  with the scatterers binned bilinearly on the image grid, each weighted by its elevation factor and placed
  at its 3-D path; shift-invariant laterally. Correlation to `reference` ~0.93 (paper configuration).

Conventions: SI units; probe frame (x lateral, y elevation, z depth); `envelope` is the compounded |I/Q| in
the simulator's own linear units, not normalised (comparable across frames; the reference's is pymust's
times pymust's irfft length, which depends on its frequency step); `bmode` is
255 (20 log10(env / max) + DR) / DR clipped to [0, 255] (pymust bmode), all zero if the envelope is.
Time zero is the first element's firing; plane-wave delays are x_e sin(theta) / c minus their minimum.
"""
from __future__ import annotations

import functools
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numba
import numpy as np
import scipy.fft
import scipy.signal
import scipy.special

from . import imaging_kernels as kern
from .scene import PRESETS, Acquisition, Probe

DB_PER_NEPER_SIMUS = 8.69  # SIMUS's dB -> Np divisor (20 / ln 10 rounded)
SPECTRUM_THRESHOLD_DB = -100.0  # frequencies kept: two-way pulse x probe^2 above this
ELEVATION_NODE_SPACING_HZ = 1.0e6  # elevation factor evaluated this far apart, interpolated in between
REFERENCE_TASKS = 4  # independent parts of the band in the reference sum (fixed: determinism)
PULSE_TAIL = 1e-4  # the pulse's support ends where its envelope falls below this fraction of its peak
FAST_PULSE_TAIL = 1e-3  # the fast preset truncates its pulse at -60 dB (the image shows 40 dB)
FAST_PATH_BIN_M = 15e-3  # path-length spacing of the fast preset's attenuation-shaped pulses
FAST_APERTURE_MARGIN_M = 0.5e-3  # receive elements kept beyond the f-number aperture (fast preset)
PREVIEW_DEPTHS = 8  # depths at which the preview's point-spread function is sampled
PREVIEW_HALF_SIZE_M = (1.2e-3, 2.0e-3)  # (axial, lateral) half-size of the preview PSF patch


@dataclass(frozen=True)
class ImageResult:
    envelope: np.ndarray  # (H, W) float32, compounded |I/Q|, linear, not normalised
    bmode: np.ndarray  # (H, W) uint8
    x_m: np.ndarray  # (W,) lateral pixel centres == acquisition.x_m
    z_m: np.ndarray  # (H,) depth pixel centres == acquisition.z_m, row 0 nearest the probe
    angles_rad: np.ndarray
    fs_hz: float
    stage_seconds: dict


# --------------------------------------------------------------------------------------------- transducer
@dataclass(frozen=True, eq=False)  # hashed by identity: `transducer` hands out one instance per setting
class Transducer:
    """What the physics needs from the probe and acquisition, derived once (SIMUS's parameter checks)."""
    c: float
    fc: float
    fs: float
    bandwidth: float  # fraction
    element_x: np.ndarray  # (E,)
    element_width: float
    sub_offset: np.ndarray  # (M,) sub-element centres relative to the element centre
    height: float
    inv_focus: float  # 1 / elevation focus, 0 when unfocused
    atten_np_m_hz: float  # attenuation in Np / m / Hz (0 when off)

    @property
    def seg_length(self) -> float:
        return self.element_width / len(self.sub_offset)

    @property
    def small_distance(self) -> float:
        return self.c / self.fc / 2

    def pulse_spectrum(self, f):
        """One-cycle windowed sine (SIMUS TXnow = 1), centred on t = 0."""
        w = 2 * np.pi * np.asarray(f, dtype=float)
        wc, T = 2 * np.pi * self.fc, 1 / self.fc
        return 1j * (_sinc(T * (w - wc) / 2) - _sinc(T * (w + wc) / 2))

    def probe_spectrum(self, f):
        """One-way probe response: square root of a generalised-normal window whose -6 dB width is the
        pulse-echo fractional bandwidth."""
        w = 2 * np.pi * np.asarray(f, dtype=float)
        wc = 2 * np.pi * self.fc
        wb = self.bandwidth * wc
        p = math.log(126) / math.log(2 * wc / wb)
        return np.sqrt(np.exp(-np.power(np.abs(w - wc) / (wb / 2 / math.log(2) ** (1 / p)), p)))

    def demodulation_gain(self, f):
        """Zero-phase gain of rf2iq's low-pass (5th-order Butterworth, cut-off half the bandwidth, applied
        forward and backward) at baseband frequency f - fc."""
        b, a = scipy.signal.butter(5, self.bandwidth * self.fc / self.fs)
        _, h = scipy.signal.freqz(b, a, worN=2 * np.pi * (np.asarray(f, dtype=float) - self.fc) / self.fs)
        return np.abs(h) ** 2

    def plane_wave_delays(self, angles):
        d = np.sin(np.asarray(angles))[:, None] * self.element_x[None, :] / self.c
        return d - d.min(axis=1, keepdims=True)


def _sinc(x):
    ax = np.abs(x) + 1e-16
    return np.sin(ax) / ax


@functools.lru_cache(maxsize=32)
def transducer(probe: Probe, acquisition: Acquisition, *, attenuation: bool = True,
               fs_hz: float | None = None) -> Transducer:
    c = acquisition.speed_of_sound_m_s
    fc = probe.center_frequency_hz
    lambda_min = c / (fc * (1 + probe.fractional_bandwidth / 2))
    n_sub = int(math.ceil(probe.element_width_m / lambda_min))
    seg = probe.element_width_m / n_sub
    return Transducer(
        c=c, fc=fc, fs=fs_hz if fs_hz is not None else acquisition.sampling_factor * fc,
        bandwidth=probe.fractional_bandwidth, element_x=probe.element_x_m.astype(float),
        element_width=probe.element_width_m,
        sub_offset=-probe.element_width_m / 2 + seg / 2 + np.arange(n_sub) * seg,
        height=probe.element_height_m,
        inv_focus=0.0 if not math.isfinite(probe.elevation_focus_m) else 1 / probe.elevation_focus_m,
        atten_np_m_hz=(acquisition.attenuation_db_cm_mhz / DB_PER_NEPER_SIMUS * 1e-4) if attenuation else 0.0)


# --------------------------------------------------------------------------------------------- image grid
@dataclass(frozen=True)
class Grid:
    """Transmit-dependent beamforming geometry of a fixed pixel grid, built once per run."""
    x: np.ndarray  # (W,)
    z: np.ndarray  # (H,)
    tx_delay: np.ndarray  # (A, H, W) plane-wave arrival time at each pixel
    tx_rotation: np.ndarray  # (A, H, W) complex64, exp(i wc tx_delay)
    half_aperture: np.ndarray  # (H,) receive aperture half-width (inf: full aperture)
    t_first: float  # first I/Q sample the beamformer can read
    n_samples: int
    read_first: np.ndarray  # (E,) lower bound of the times the beamformer reads from each element
    read_last: np.ndarray  # (E,) upper bound


def plane_wave_arrival(xd: Transducer, angle: float, x, z):
    """First arrival of the plane wave steered by `angle` at (x, z): the envelope of the elements' wavelets
    (min over a continuous aperture of delay + distance), i.e. the plane front inside the insonified zone and
    the edge element's circular wave outside it, as DASMTX computes it."""
    s, co = math.sin(angle), math.cos(angle)
    xa, xb = xd.element_x[0], xd.element_x[-1]
    offset = min(xa * s, xb * s)
    x, z = np.broadcast_arrays(np.asarray(x, float), np.asarray(z, float))
    foot = x - z * math.tan(angle)
    edge = np.clip(foot, xa, xb)
    inside = (foot >= xa) & (foot <= xb)
    d = np.where(inside, x * s + z * co - offset, edge * s - offset + np.hypot(x - edge, z))
    return d / xd.c


@functools.lru_cache(maxsize=8)
def _grid(probe: Probe, acquisition: Acquisition, angles: tuple, fs_hz: float) -> Grid:
    """Beamforming geometry of the acquisition's pixel grid for these transmits (once per run): transmit
    arrivals, receive apertures and the time window (overall and per element) the beamformer reads."""
    xd = transducer(probe, acquisition, fs_hz=fs_hz)
    x, z = acquisition.x_m, acquisition.z_m
    xx, zz = np.meshgrid(x, z)
    tx = np.stack([plane_wave_arrival(xd, a, xx, zz) for a in angles])
    f_number = acquisition.receive_f_number
    half = z / (2 * f_number) if f_number > 0 else np.full(len(z), np.inf)
    farthest = np.maximum(np.abs(xx - xd.element_x[0]), np.abs(xx - xd.element_x[-1]))
    reach = np.minimum(farthest, half[:, None])
    t_lo = float(np.min(tx + zz[None] / xd.c))
    t_hi = float(np.max(tx + np.hypot(reach, zz)[None] / xd.c))
    t_first = max(0.0, t_lo - 2 / xd.fs)
    n_samples = int(math.ceil((t_hi - t_first) * xd.fs)) + 3
    # an element is read only by pixels whose aperture holds it: no shallower than 2 F times its lateral
    # distance to the crop, where transmit + receive take at least (1 + cos(max angle)) z / c
    outside = np.maximum(0.0, np.maximum(x[0] - xd.element_x, xd.element_x - x[-1]))
    z_reach = np.maximum(z[0], 2 * f_number * outside) if f_number > 0 else np.full(len(outside), z[0])
    read_first = np.maximum(t_first, z_reach * (1 + np.min(np.cos(angles))) / xd.c - 2 / xd.fs)
    return Grid(x=x, z=z, tx_delay=tx, tx_rotation=np.exp(1j * 2 * np.pi * xd.fc * tx).astype(np.complex64),
                half_aperture=half, t_first=t_first, n_samples=n_samples, read_first=read_first,
                read_last=np.full(len(outside), t_first + n_samples / xd.fs))


@functools.lru_cache(maxsize=8)
def _pulse_support(xd: Transducer, tail: float = PULSE_TAIL) -> float:
    """Half-duration of the two-way pulse: from its centre to where its envelope stays below `tail` times
    its peak."""
    t, h = _baseband_pulse(xd, 16 * xd.fs)
    env = np.abs(h)
    return float(np.max(np.abs(t[env > tail * env.max()])))


def _baseband_pulse(xd: Transducer, rate: float, n_fft: int = 1 << 14):
    """Two-way baseband pulse through the demodulation filter, sampled at `rate`, time-centred:
    h(t) = 2 int conj(W(f)) H(f - fc) exp(i 2 pi (f - fc) t) df, W = pulse x probe^2."""
    df = rate / n_fft
    f = np.arange(int(2 * xd.fc / df) + 1) * df
    w = xd.pulse_spectrum(f) * xd.probe_spectrum(f) ** 2
    spec = np.zeros(n_fft, complex)
    spec[: len(f)] = np.conj(w) * xd.demodulation_gain(f)
    n = np.fft.fftfreq(n_fft, d=1 / n_fft).astype(int)
    t = n / rate
    h = 2 * df * n_fft * np.fft.ifft(spec) * np.exp(-1j * 2 * np.pi * xd.fc * t)
    order = np.argsort(t)
    return t[order], h[order]


# --------------------------------------------------------------------------------------------- reference
def _threads() -> int:
    return max(1, min(numba.get_num_threads(), os.cpu_count() or 1))


def _geometry(xd: Transducer, pos: np.ndarray, elevation: bool):
    n, n_el, n_sub = len(pos), len(xd.element_x), len(xd.sub_offset)
    r = np.empty((n, n_el, n_sub))
    amp = np.empty((n, n_el, n_sub))
    rm = np.empty((n, n_el))
    kern.scatterer_geometry(pos, xd.element_x, xd.sub_offset, 2 * np.pi * xd.fc / xd.c, xd.seg_length,
                            xd.small_distance, 1.0 if elevation else 0.5, r, amp, rm)
    return r, amp, rm


def reference_spectra(xd: Transducer, pos: np.ndarray, rc: np.ndarray, angles, period_s: float,
                      elevation: bool, block: int = 512):
    """SIMUS received spectra S[k, e, a] at f_k = k df (df = fs / n_fft, the FFT length covering
    `period_s`), for the frequencies SIMUS keeps. Returns (k_first, S, n_fft); S includes SIMUS's
    integration factor (df, times the element width in 2-D)."""
    n_fft = scipy.fft.next_fast_len(int(math.ceil(period_s * xd.fs)))
    df = xd.fs / n_fft
    f_all = np.arange(int(2 * xd.fc / df) + 1) * df
    # SIMUS thresholds the one-way spectrum; what reaches the RF is the two-way one, so thresholding that
    # drops only components below -100 dB of the RF (and 15 % of the frequencies)
    gain = np.abs(xd.pulse_spectrum(f_all) * xd.probe_spectrum(f_all) ** 2)
    keep = np.nonzero(20 * np.log10(1e-200 + gain / gain.max()) > SPECTRUM_THRESHOLD_DB)[0]
    k_first, n_freq = int(keep[0]), int(keep[-1] - keep[0] + 1)
    f = f_all[k_first: k_first + n_freq]
    n_el, n_ang = len(xd.element_x), len(angles)
    spectra = np.zeros((n_freq, n_el, n_ang), np.complex64)
    if len(pos) == 0:
        return k_first, spectra, n_fft

    r, amp, rm = _geometry(xd, pos, elevation)
    delays = xd.plane_wave_delays(angles)  # (A, E)
    steering = np.exp(1j * 2 * np.pi * f[:, None, None] * delays.T[None]).astype(np.complex64)  # (F, E, A)
    transmit_gain = (xd.pulse_spectrum(f) * xd.probe_spectrum(f)).astype(np.complex64)
    receive_gain = xd.probe_spectrum(f) * df * (1.0 if elevation else xd.element_width)
    # points behind the array get no transmitted pressure (SIMUS isOUT)
    weight = np.where(pos[:, 2] >= 0, rc, 0.0).astype(np.complex64)
    y = pos[:, 1].copy()
    n_scat, n_sub = len(pos), len(xd.sub_offset)
    step = np.empty((n_scat, n_sub, n_el), np.complex64)
    kern.propagation_state(r, amp, f[0], df, xd.atten_np_m_hz, xd.c, np.empty_like(step), step)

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
        kern.propagation_state(r, amp, f[k_start], df, xd.atten_np_m_hz, xd.c, state,
                               np.empty_like(state))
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
            spectra[k0:k1] *= receive_gain[k0:k1, None, None].astype(np.complex64)

    with ThreadPoolExecutor(_threads()) as pool:
        for fut in [pool.submit(run, part) for part in tasks]:
            fut.result()
    return k_first, spectra, n_fft


def _spectra_to_time(xd: Transducer, k_first, spectra, n_fft, t_first, n_samples, baseband: bool):
    """Analytic signals (or baseband I/Q through the demodulation filter) on t_first + n / fs, from spectra
    on f_k = k fs / n_fft. Returns (E, A, T) complex64 (the beamformer's element-major layout)."""
    n_freq = spectra.shape[0]
    f = (k_first + np.arange(n_freq)) * xd.fs / n_fft
    scale = 2 * np.exp(1j * 2 * np.pi * f * t_first)
    if baseband:
        scale = scale * xd.demodulation_gain(f)
    buf = np.zeros((n_fft, spectra.shape[1], spectra.shape[2]), np.complex64)
    buf[k_first: k_first + n_freq] = np.conj(spectra) * scale[:, None, None].astype(np.complex64)
    sig = scipy.fft.ifft(buf, axis=0, workers=_threads())[:n_samples] * n_fft
    if baseband:
        t = t_first + np.arange(n_samples) / xd.fs
        sig *= np.exp(-1j * 2 * np.pi * xd.fc * t)[:, None, None]
    return np.ascontiguousarray(np.transpose(sig, (1, 2, 0))).astype(np.complex64)


def _echo_spans(xd: Transducer, pos, angles):
    """Per element, an upper bound of the last echo's arrival (the last-firing element's edge wave
    included) and the earliest arrival (E,) each."""
    d_el = np.sqrt((pos[:, None, 0] - xd.element_x[None, :]) ** 2 + pos[:, None, 1] ** 2 + pos[:, None, 2] ** 2)
    transmit_last = float(xd.plane_wave_delays(angles).max()) + (d_el.max(axis=1) + xd.element_width) / xd.c
    last = np.max(transmit_last[:, None] + (d_el + xd.element_width) / xd.c, axis=0)
    first = np.min(d_el, axis=0) * (1 + np.min(np.cos(angles))) / xd.c
    return last, first


def _alias_free_period(xd: Transducer, pos, angles, read_first, read_last) -> float:
    """The shortest period of the frequency sampling for which no echo's periodic copy lands where the
    signals are read: read_first/read_last (E,) the time range each element's signal is read over."""
    support = _pulse_support(xd)
    last, first = _echo_spans(xd, pos, angles)
    return float(max(np.max(last - read_first), np.max(read_last - first), 0.0)) + 2 * support


def simulate_rf(positions_probe_m, amplitudes, probe: Probe, acquisition: Acquisition, angles_rad, *,
                elevation: bool = True, attenuation: bool = True, fs_hz: float | None = None,
                t_first: float = 0.0, n_samples: int | None = None, baseband: bool = False) -> np.ndarray:
    """Reference-preset RF (real, (A, T, E) as pymust's (T, E) per transmit) on t_first + n / fs, or the
    baseband I/Q (complex) when `baseband`. The RF equals n_fft x pymust's (pymust's irfft normalisation).
    n_samples=None: up to the last echo."""
    xd = transducer(probe, acquisition, attenuation=attenuation, fs_hz=fs_hz)
    pos, rc = _scatterers(positions_probe_m, amplitudes, elevation)
    angles = np.atleast_1d(np.asarray(angles_rad, float))
    n_el = len(xd.element_x)
    if len(pos) == 0:
        n = 1 if n_samples is None else n_samples
        return np.zeros((len(angles), n, n_el), np.complex64 if baseband else np.float32)
    if n_samples is None:
        n_samples = int(math.ceil((_echo_spans(xd, pos, angles)[0].max() + _pulse_support(xd) - t_first) * xd.fs))
    t_last = t_first + n_samples / xd.fs
    period = _alias_free_period(xd, pos, angles, np.full(n_el, t_first), np.full(n_el, t_last))
    k_first, spectra, n_fft = reference_spectra(xd, pos, rc, angles, period, elevation)
    sig = _spectra_to_time(xd, k_first, spectra, n_fft, t_first, n_samples, baseband)
    return np.transpose(sig if baseband else sig.real, (1, 2, 0))


def _reference_iq(xd, pos, rc, angles, grid: Grid, elevation):
    period = _alias_free_period(xd, pos, angles, grid.read_first, grid.read_last)
    k_first, spectra, n_fft = reference_spectra(xd, pos, rc, angles, period, elevation)
    return _spectra_to_time(xd, k_first, spectra, n_fft, grid.t_first, grid.n_samples, baseband=True)


# --------------------------------------------------------------------------------------------- fast
def plane_wave_transmit(xd: Transducer, pos, angles, elevation: bool):
    """Narrow-band transmit field at fc of each steered plane wave at each scatterer, by stationary phase
    over a continuous aperture: sum_e P_ie exp(i k c delay_e) ~ (1/pitch) P(x*) sqrt(pi / phi'') F(u_a, u_b)
    exp(i phi*), x* the element the front comes from, F the Fresnel integral across the aperture's edges
    (1 + i inside the insonified zone, a taper and the edge wave outside it). Returns the field (N, A), the
    arrival time (N, A) and the transmit path length (N, A)."""
    k = 2 * np.pi * xd.fc / xd.c
    pitch = float(xd.element_x[1] - xd.element_x[0]) if len(xd.element_x) > 1 else xd.element_width
    x = pos[:, 0:1]
    depth = np.maximum(np.hypot(pos[:, 2], pos[:, 1]), xd.small_distance)[:, None]  # 3-D path in the x-z plane
    s, co = np.sin(angles)[None, :], np.cos(angles)[None, :]
    offset = np.minimum(xd.element_x[0] * s, xd.element_x[-1] * s)
    foot = x - depth * s / co
    path = depth / co
    curvature = k * co ** 3 / depth  # phi'' of the phase along the aperture at the foot
    scale = np.sqrt(curvature / np.pi)
    lower = (xd.element_x[0] - pitch / 2 - foot) * scale
    upper = (xd.element_x[-1] + pitch / 2 - foot) * scale
    s_up, c_up = scipy.special.fresnel(upper)
    s_lo, c_lo = scipy.special.fresnel(lower)
    aperture = (c_up - c_lo) + 1j * (s_up - s_lo)
    u = np.abs(k * xd.seg_length / 2 * s) + 1e-16
    element = co * np.sin(u) / u / path ** (1.0 if elevation else 0.5)  # obliquity x directivity / spreading
    sub_array = np.mean(np.cos(k * xd.sub_offset[:, None, None] * s[None]), axis=0)
    phase = k * (x * s + depth * co - offset)
    field = (element * sub_array / pitch * np.sqrt(np.pi / curvature) * aperture * np.exp(1j * phase)
             * np.exp(-xd.atten_np_m_hz * xd.fc * path))
    arrival = np.stack([plane_wave_arrival(xd, a, pos[:, 0], depth[:, 0]) for a in angles], axis=1)
    if elevation:
        factor = np.empty(field.shape, np.complex128)
        group_path = np.empty(field.shape)
        kern.elevation_factors(k, pos[:, 1].copy(), path, xd.inv_focus, xd.height, factor, group_path)
        field *= factor
        arrival += group_path / xd.c
    return field, arrival, path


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


def _fast_iq(xd: Transducer, pos, rc, angles, grid: Grid, elevation, f_number):
    n, n_el, n_ang = len(pos), len(xd.element_x), len(angles)
    if n == 0:
        return np.zeros((n_el, n_ang, grid.n_samples), np.complex64)
    # receive elements any pixel near the scatterer can use (f-number aperture, plus a margin)
    reach = (pos[:, 2] / (2 * f_number) if f_number > 0 else np.full(n, np.inf)) + FAST_APERTURE_MARGIN_M
    e_lo = np.searchsorted(xd.element_x, pos[:, 0] - reach, side="left").astype(np.int64)
    e_hi = np.searchsorted(xd.element_x, pos[:, 0] + reach, side="right").astype(np.int64)
    kc = 2 * np.pi * xd.fc / xd.c
    resp_rx = np.zeros((n, n_el), np.complex128)
    rm_rx = np.zeros((n, n_el))
    kern.receive_responses(pos, xd.element_x, xd.sub_offset, kc, xd.seg_length, xd.small_distance,
                           1.0 if elevation else 0.5, xd.atten_np_m_hz * xd.fc, elevation, xd.inv_focus,
                           xd.height, e_lo, e_hi, resp_rx, rm_rx)
    tx_weight, tx_delay, _ = plane_wave_transmit(xd, pos, angles, elevation)
    tx_weight *= np.where(pos[:, 2] >= 0, rc, 0.0)[:, None] * (1.0 if elevation else xd.element_width)

    # impulses on a padded window (echoes just outside it still ring into it), then one FFT convolution per
    # attenuation path length; the results are blended by the path length each output time corresponds to
    pad = int(math.ceil(_pulse_support(xd, FAST_PULSE_TAIL) * xd.fs)) + 2
    n_fft = scipy.fft.next_fast_len(grid.n_samples + 2 * pad)
    t0 = grid.t_first - pad / xd.fs
    buf = np.zeros((n_el, n_ang, n_fft), np.complex64)
    kern.deposit_echoes(buf, t0, xd.fs, xd.c, tx_delay, tx_weight, resp_rx, rm_rx, e_lo, e_hi)
    spectrum = scipy.fft.fft(buf, axis=-1, workers=_threads())
    t = grid.t_first + np.arange(grid.n_samples) / xd.fs
    # path length ~ c t less half the largest steering delay (the front leaves the array over that time)
    path_of_t = np.maximum(0.0, xd.c * (t - 0.5 * float(xd.plane_wave_delays(angles).max())))
    n_bins = int(math.ceil(path_of_t.max() / FAST_PATH_BIN_M)) + 1 if xd.atten_np_m_hz > 0 else 1
    pulses = _pulse_spectra(xd, n_fft, tuple(b * FAST_PATH_BIN_M for b in range(n_bins)))
    blend = np.clip(1 - np.abs(path_of_t[None, :] / FAST_PATH_BIN_M - np.arange(n_bins)[:, None]), 0, 1)
    iq = np.zeros((n_el, n_ang, grid.n_samples), np.complex64)
    for b in range(n_bins):
        if not np.any(blend[b]):
            continue
        conv = scipy.fft.ifft(spectrum * pulses[b], axis=-1, workers=_threads())[..., pad: pad + grid.n_samples]
        iq += conv * blend[b].astype(np.float32) if n_bins > 1 else conv
    return iq


# --------------------------------------------------------------------------------------------- preview
@functools.lru_cache(maxsize=8)
def _psf_bank(probe: Probe, acquisition: Acquisition, angles: tuple, elevation: bool, attenuation: bool,
              receive_apodization: str):
    """Compounded point-spread functions of the fast model for a point on the axis of the crop (y = 0) at
    PREVIEW_DEPTHS depths, demodulated axially by exp(-2 i kc dz) so that they are smooth (baseband).
    Returns the depths (K,), the kernels' half-sizes (hz, hx), the padded image shape they convolve and
    their 2-D spectra (K, ...) at the FFT size of that linear convolution."""
    xd = transducer(probe, acquisition, attenuation=attenuation)
    grid = _grid(probe, acquisition, angles, xd.fs)
    step = acquisition.pixel_size_m
    hz, hx = (int(math.ceil(h / step)) for h in PREVIEW_HALF_SIZE_M)
    col = len(grid.x) // 2
    rows = np.unique(np.round(np.linspace(hz, len(grid.z) - 1 - hz, PREVIEW_DEPTHS)).astype(int)
                     .clip(0, len(grid.z) - 1))
    kc = 2 * np.pi * xd.fc / xd.c
    dz = (np.arange(-hz, hz + 1) * step)[:, None]
    kernels = []
    for row in rows:
        point = np.array([[grid.x[col], 0.0, grid.z[row]]])
        iq = _fast_iq(xd, point, np.ones(1), np.asarray(angles), grid, elevation, acquisition.receive_f_number)
        r0, r1 = max(0, row - hz), min(len(grid.z), row + hz + 1)
        c0, c1 = max(0, col - hx), min(len(grid.x), col + hx + 1)
        patch = np.zeros((2 * hz + 1, 2 * hx + 1), np.complex128)
        patch[r0 - row + hz: r1 - row + hz, c0 - col + hx: c1 - col + hx] = _beamform(
            xd, iq, grid, rows=slice(r0, r1), cols=slice(c0, c1), receive_apodization=receive_apodization)
        kernels.append(patch * np.exp(-2j * kc * dz))
    shape = (len(grid.z) + 2 * hz, len(grid.x) + 2 * hx)
    fft_shape = tuple(scipy.fft.next_fast_len(n + 2 * h) for n, h in zip(shape, (hz, hx)))
    spectra = scipy.fft.fft2(np.array(kernels), fft_shape).astype(np.complex64)
    return grid.z[rows], (hz, hx), shape, spectra


@functools.lru_cache(maxsize=8)
def _in_plane_elevation(xd: Transducer, max_depth_m: float):
    """Elevation factor and group path at y = 0 on a uniform 5 um depth grid (once per run): in the imaging
    plane they depend on depth alone, and are smooth enough there for linear interpolation. Returns the
    grid's start and step and a (D, 2) complex table of (factor, group path)."""
    step = 5e-6
    depth = np.arange(xd.small_distance, max_depth_m + 1e-3, step)
    factor, path = np.empty((len(depth), 1), np.complex128), np.empty((len(depth), 1))
    kern.elevation_factors(2 * np.pi * xd.fc / xd.c, np.zeros(len(depth)), depth[:, None], xd.inv_focus,
                           xd.height, factor, path)
    return float(depth[0]), step, np.column_stack([factor[:, 0], path[:, 0]])


def _preview_image(xd: Transducer, pos, rc, probe, acquisition, angles, elevation, attenuation,
                   receive_apodization):
    depths, (hz, hx), shape, kernel_spectra = _psf_bank(probe, acquisition, tuple(angles), elevation,
                                                        attenuation, receive_apodization)
    n_k, fft_shape = len(depths), kernel_spectra.shape[1:]
    x, z = acquisition.x_m, acquisition.z_m
    step = acquisition.pixel_size_m
    kc = 2 * np.pi * xd.fc / xd.c
    # off the imaging plane the echo travels the 3-D path, scaled and phase-shifted by the elevation
    # factor (two-way, relative to the in-plane point the PSF bank holds) and delayed by its group delay
    depth = np.maximum(np.hypot(pos[:, 2], pos[:, 1]), xd.small_distance)
    weight = rc * np.exp(-2j * kc * depth)
    if elevation:
        in_plane = np.maximum(pos[:, 2], xd.small_distance)
        f_off, d_off = np.empty((len(pos), 1), np.complex128), np.empty((len(pos), 1))
        kern.elevation_factors(kc, pos[:, 1].copy(), depth[:, None], xd.inv_focus, xd.height, f_off, d_off)
        table_start, table_step, table = _in_plane_elevation(xd, float(acquisition.crop_z_m[1]))
        # The table is uniform: index arithmetic instead of np.interp's binary search (10x faster here).
        where = np.clip((in_plane - table_start) / table_step, 0, len(table) - 1.000001)
        below = where.astype(np.int64)
        frac = (where - below)[:, None]
        f_on, d_on = (table[below] * (1 - frac) + table[below + 1] * frac).T
        d_on = d_on.real
        weight = weight * np.conj(f_off[:, 0] / f_on * in_plane / depth) ** 2
        depth = depth + d_off[:, 0] - d_on
    u = (depth - z[0]) / step + hz
    v = (pos[:, 0] - x[0]) / step + hx
    inside = (u >= 0) & (u < shape[0] - 1) & (v >= 0) & (v < shape[1] - 1) & (pos[:, 2] >= 0)
    u, v, weight, depth = u[inside], v[inside], weight[inside], depth[inside]
    # each scatterer is split between the two PSF depths around it and the four pixels around it
    kz = np.interp(depth, depths, np.arange(n_k))
    grids = np.zeros((n_k,) + shape, np.complex128)
    kern.bin_on_psf_grids(u, v, kz, weight.astype(np.complex128), grids)
    total = np.zeros(fft_shape, np.complex64)
    for k in range(n_k):
        if np.any(grids[k]):
            total += scipy.fft.fft2(grids[k].astype(np.complex64), fft_shape, workers=_threads()) * kernel_spectra[k]
    full = scipy.fft.ifft2(total, workers=_threads())
    return full[2 * hz: 2 * hz + len(z), 2 * hx: 2 * hx + len(x)]


# --------------------------------------------------------------------------------------------- pipeline
def _scatterers(positions_probe_m, amplitudes, elevation: bool):
    pos = np.array(positions_probe_m, dtype=float).reshape(-1, 3)
    rc = np.array(amplitudes, dtype=float).reshape(-1)
    if len(rc) != len(pos):
        raise ValueError(f"amplitudes: got {len(rc)}, expected one per scatterer ({len(pos)})")
    if not elevation:
        pos[:, 1] = 0.0
    return np.ascontiguousarray(pos), rc


def _beamform(xd: Transducer, iq, grid: Grid, *, rows=slice(None), cols=slice(None),
              receive_apodization: str = "rect"):
    tx = np.ascontiguousarray(grid.tx_delay[:, rows, cols])
    rot = np.ascontiguousarray(grid.tx_rotation[:, rows, cols])
    z, x = grid.z[rows], grid.x[cols]
    out = np.empty((len(z), len(x)), np.complex128)
    kern.delay_and_sum(iq, grid.t_first, xd.fs, 1 / xd.c, x, z, xd.element_x, tx, rot,
                       grid.half_aperture[rows], receive_apodization == "hann", 2 * np.pi * xd.fc, out)
    return out


def log_compress(envelope: np.ndarray, dynamic_range_db: float) -> np.ndarray:
    """pymust bmode: 255 (20 log10(env / max) + DR) / DR, clipped to [0, 255], truncated to uint8."""
    peak = float(np.max(envelope)) if envelope.size else 0.0
    if not peak > 0:
        return np.zeros(envelope.shape, np.uint8)
    with np.errstate(divide="ignore"):
        level = 255 * (20 * np.log10(envelope / peak) + dynamic_range_db) / dynamic_range_db
    return np.clip(level, 0, 255).astype(np.uint8)


def transmit_angles(acquisition: Acquisition, compounding: bool = True) -> np.ndarray:
    """Steering angles; without compounding the single central wave (the middle of the steering range)."""
    if compounding:
        return acquisition.steering_angles_rad
    return np.array([(acquisition.steering_min_rad + acquisition.steering_max_rad) / 2])


def simulate_image(positions_probe_m, amplitudes, probe: Probe, acquisition: Acquisition, preset=None, *,
                   elevation: bool = True, attenuation: bool = True, compounding: bool = True,
                   receive_apodization: str = "rect") -> ImageResult:
    """B-mode image of scatterers (N, 3) in the probe frame with amplitudes (N,), on acquisition's grid.

    preset: reference | fast | preview (None: acquisition.preset). elevation=False ignores y (2-D SIMUS);
    attenuation=False drops attenuation; compounding=False uses the central plane wave only.
    receive_apodization: "rect" (pymust DASMTX) or "hann" across the f-number aperture.
    """
    preset = acquisition.preset if preset is None else preset
    if preset not in PRESETS:
        raise ValueError(f"preset: got {preset!r}, expected one of {PRESETS}")
    if receive_apodization not in ("rect", "hann"):
        raise ValueError(f"receive_apodization: got {receive_apodization!r}, expected 'rect' or 'hann'")
    angles = transmit_angles(acquisition, compounding)
    xd = transducer(probe, acquisition, attenuation=attenuation)
    seconds = {}
    t = time.perf_counter()
    grid = _grid(probe, acquisition, tuple(angles), xd.fs)
    pos, rc = _scatterers(positions_probe_m, amplitudes, elevation)
    pos, rc = _within_reach(xd, pos, rc, angles, grid)
    seconds["setup"] = time.perf_counter() - t
    if preset == "preview":
        t = time.perf_counter()
        image = _preview_image(xd, pos, rc, probe, acquisition, angles, elevation, attenuation,
                               receive_apodization)
        seconds["psf_convolution"] = time.perf_counter() - t
    else:
        t = time.perf_counter()
        if preset == "reference":
            iq = _reference_iq(xd, pos, rc, angles, grid, elevation) if len(pos) else None
        else:
            iq = _fast_iq(xd, pos, rc, angles, grid, elevation, acquisition.receive_f_number)
        seconds["rf"] = time.perf_counter() - t
        t = time.perf_counter()
        image = (_beamform(xd, iq, grid, receive_apodization=receive_apodization) if iq is not None
                 else np.zeros((len(grid.z), len(grid.x)), np.complex128))
        seconds["beamform"] = time.perf_counter() - t
    t = time.perf_counter()
    envelope = np.abs(image).astype(np.float32)
    bmode = log_compress(envelope, acquisition.dynamic_range_db)
    seconds["envelope"] = time.perf_counter() - t
    return ImageResult(envelope=envelope, bmode=bmode, x_m=acquisition.x_m, z_m=acquisition.z_m,
                       angles_rad=angles, fs_hz=xd.fs, stage_seconds=seconds)


def _within_reach(xd: Transducer, pos, rc, angles, grid: Grid):
    """Drop scatterers whose earliest echo comes after the last sample the image reads: they cannot
    contribute, and keeping them would only lengthen the simulated window."""
    if len(pos) == 0:
        return pos, rc
    depth = np.hypot(pos[:, 2], pos[:, 1])
    # A scatterer inside the crop, no further off-plane than the deepest row's receive aperture reaches,
    # echoes no later than that row's pixels, which the window holds: the pipeline's cropped scatterers
    # skip the per-angle test.
    half_pixel = (grid.x[1] - grid.x[0]) / 2 if len(grid.x) > 1 else 0.0
    if (pos[:, 2].max() <= grid.z[-1] + half_pixel and np.abs(pos[:, 1]).max() <= grid.half_aperture[-1]
            and pos[:, 0].min() >= grid.x[0] - half_pixel and pos[:, 0].max() <= grid.x[-1] + half_pixel):
        return pos, rc
    earliest = np.min([plane_wave_arrival(xd, a, pos[:, 0], depth) for a in angles], axis=0) + depth / xd.c
    keep = earliest - _pulse_support(xd) <= grid.t_first + grid.n_samples / xd.fs
    return np.ascontiguousarray(pos[keep]), rc[keep]


def warm_up(probe: Probe, acquisition: Acquisition, preset=None) -> float:
    """Compile every kernel the preset uses and build the per-run tables (grid delays, pulse table, PSF
    bank) on a three-scatterer input; returns the seconds it took."""
    t = time.perf_counter()
    z_mid = float(np.mean(acquisition.crop_z_m))
    points = np.array([[0.0, 0.0, z_mid], [1e-3, 5e-4, z_mid], [-1e-3, -5e-4, z_mid + 1e-3]])
    for elevation in (True, False):
        simulate_image(points, np.ones(3), probe, acquisition, preset, elevation=elevation)
    return time.perf_counter() - t
