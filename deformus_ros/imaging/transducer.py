"""The transducer: what the physics needs from the probe and the acquisition (SIMUS's parameter checks),
the transmitted pulse, the probe's electro-acoustic response and the demodulation filter.

The pulse is a one-cycle windowed sine through the probe's two-way response (generalised-normal window of
the fractional bandwidth); attenuation is linear in frequency (dB/cm/MHz). Each element is split into
M = ceil(width / lambda_min) sub-elements.
"""
from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass

import numba
import numpy as np
import scipy.signal

from ..scene import Acquisition, Probe

DB_PER_NEPER_SIMUS = 8.69  # SIMUS's dB -> Np divisor (20 / ln 10 rounded)
PULSE_TAIL = 1e-4  # the pulse's support ends where its envelope falls below this fraction of its peak


@dataclass(frozen=True, eq=False)  # hashed by identity: `transducer` hands out one instance per setting
class Transducer:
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

    @property
    def pitch(self) -> float:
        return float(self.element_x[1] - self.element_x[0]) if len(self.element_x) > 1 else self.element_width

    def elements_within(self, x, reach):
        """[lo, hi) of the elements whose centres lie within `reach` of x (arrays alike)."""
        x = np.asarray(x, dtype=float)
        return self.elements_below(x - reach), self.elements_below(x + reach, inclusive=True)

    def elements_below(self, value, inclusive: bool = False):
        """How many element centres lie below `value` (at or below it, `inclusive`): searchsorted on
        element_x, left (right), 4x faster for a frame's scatterers: estimated from the uniform pitch, then
        corrected by one element where rounding put the estimate beside a centre."""
        n, centres = len(self.element_x), self.element_x
        before = np.less_equal if inclusive else np.less
        j = np.clip(np.ceil((np.asarray(value, dtype=float) - centres[0]) / self.pitch), 0, n).astype(np.int64)
        j = np.where((j > 0) & ~before(centres[np.maximum(j - 1, 0)], value), j - 1, j)
        return np.where((j < n) & before(centres[np.minimum(j, n - 1)], value), j + 1, j)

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

    def steering_origin_m(self, sines):
        """c x the time the first element fires in a plane wave of each steering sine: the smallest
        x_e sin(theta), at one end of the array (the origin the arrival and delay formulas subtract)."""
        return np.minimum(self.element_x[0] * sines, self.element_x[-1] * sines)

    def plane_wave_delays(self, angles):
        """Transmit delays (A, E) of steered plane waves: x_e sin(theta) / c less their minimum."""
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


def baseband_pulse(xd: Transducer, rate: float, n_fft: int = 1 << 14):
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


@functools.lru_cache(maxsize=8)
def pulse_support(xd: Transducer, tail: float = PULSE_TAIL) -> float:
    """Half-duration of the two-way pulse: from its centre to where its envelope stays below `tail` times
    its peak."""
    t, h = baseband_pulse(xd, 16 * xd.fs)
    env = np.abs(h)
    return float(np.max(np.abs(t[env > tail * env.max()])))


ELEVATION_BAND_NODES = 9  # frequencies over the pulse's band at which a narrow-band model weighs the elevation
BAND_TABLE_STEP_M = (25e-6, 50e-6)  # (elevation, distance) spacing of the band-magnitude table
BAND_TABLE_ROUNDING_M = (0.5e-3, 5e-3)  # its extent is rounded up to these, so that a run reuses it


def elevation_band(xd: Transducer) -> tuple[np.ndarray, np.ndarray]:
    """Wavenumbers (J,) across the two-way pulse's band (fc (1 -+ bandwidth)) and the weights (J,) of its
    power spectrum there, summing to 1 (before attenuation)."""
    f = xd.fc * (1 + xd.bandwidth * np.linspace(-1, 1, ELEVATION_BAND_NODES))
    power = np.abs(xd.pulse_spectrum(f) * xd.probe_spectrum(f) ** 2) ** 2
    return 2 * np.pi * f / xd.c, power / power.sum()


def band_table(xd: Transducer, max_elevation_m: float, max_distance_m: float):
    """The elevation factor's band magnitude (see `band_magnitudes`) tabulated over |y| <= max_elevation_m
    and distances up to max_distance_m (rounded up): (table, dy, r0, dr), the arguments the narrow-band
    kernels take."""
    (ry, rr) = BAND_TABLE_ROUNDING_M
    return _band_table(xd, ry * max(1, math.ceil(max_elevation_m / ry - 1e-9)),
                       rr * max(1, math.ceil(max_distance_m / rr - 1e-9)))


@functools.lru_cache(maxsize=8)
def _band_table(xd: Transducer, y_max: float, r_max: float):
    from .transducer_kernels import band_magnitudes
    dy, dr = BAND_TABLE_STEP_M
    ys = np.arange(int(math.ceil(y_max / dy)) + 2) * dy
    rs = xd.small_distance + np.arange(int(math.ceil((r_max - xd.small_distance) / dr)) + 2) * dr
    table = np.empty((len(ys), len(rs)))
    band_k, power = elevation_band(xd)
    # amplitude exp(-a f r) = exp(-a c k r / (2 pi))
    band_magnitudes(band_k, power, xd.atten_np_m_hz * xd.c / (2 * np.pi), ys, rs, xd.inv_focus, xd.height, table)
    return table, dy, float(rs[0]), dr


def worker_threads() -> int:
    """Threads for the FFTs and the reference sum: numba's setting, at most the machine's cores."""
    return max(1, min(numba.get_num_threads(), os.cpu_count() or 1))
