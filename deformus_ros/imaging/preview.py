"""The PSF preview model: the compounded point-spread function of the fast model every millimetre in depth
(per run), convolved (FFT, strip by strip along depth) with the scatterers binned bilinearly on the image
grid, each weighted by its elevation factor and placed at its 3-D path; shift-invariant laterally.

Coupling: an uncoupled part of the aperture scales each scatterer's echo by the coupled share of its
transmit (the Fresnel sum over the coupled runs against the whole aperture's, averaged over the transmits)
and of its receive aperture; the PSF's shape stays the whole aperture's.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np
import scipy.fft

from ..scene import Acquisition, Probe
from .beamforming import beamform
from .fast import coupled_runs, fast_iq, run_edges
from .grid import image_grid
from .preview_kernels import bin_on_psf_strips, path_and_weight, transmit_shares
from .transducer import Transducer, band_table, transducer, worker_threads
from .transducer_kernels import elevation_factors

PREVIEW_DEPTH_STEP_M = 1.0e-3  # spacing of the depths at which the preview's point-spread function is sampled
PREVIEW_HALF_SIZE_M = (1.2e-3, 2.0e-3)  # (axial, lateral) half-size of the preview PSF patch


@dataclass(frozen=True)
class PsfBank:
    """Point-spread functions at depths rows[k] (pixel rows of the image), each convolving only the strip
    of (padded) rows strips[k] = [first, stop) its scatterers can occupy."""
    depths: np.ndarray  # (K,) m
    half_size: tuple  # (hz, hx) pixels
    shape: tuple  # the padded image the scatterers are binned on: (H + 2 hz, W + 2 hx)
    strips: np.ndarray  # (K, 2) int
    spectra: np.ndarray  # (K, S, L) complex64, each kernel's 2-D spectrum at the strips' FFT size


@functools.lru_cache(maxsize=8)
def _psf_bank(probe: Probe, acquisition: Acquisition, angles: tuple, elevation: bool, attenuation: bool,
              receive_apodization: str) -> PsfBank:
    """Compounded point-spread functions of the fast model for a point on the axis of the crop (y = 0),
    every PREVIEW_DEPTH_STEP_M in depth, demodulated axially by exp(-2 i kc dz) so that they are smooth
    (baseband) and divided by the in-plane elevation factor (two-way), which varies too fast with depth in
    the elevation near field to be interpolated between them: each scatterer gets its own instead."""
    xd = transducer(probe, acquisition, attenuation=attenuation)
    step = acquisition.pixel_size_m
    hz, hx = (int(math.ceil(h / step)) for h in PREVIEW_HALF_SIZE_M)
    z, n_rows = acquisition.z_m, len(acquisition.z_m)
    rows = np.unique(np.round(np.linspace(0, n_rows - 1, max(2, int(round((n_rows - 1) * step
                                                                       / PREVIEW_DEPTH_STEP_M)) + 1))).astype(int))
    # The PSFs are beamformed on the crop grown by a patch's half-height above (as far as the probe face)
    # and below, so that the first and last depths have whole patches too; the pixels stay the crop's.
    pitch = (acquisition.crop_z_m[1] - acquisition.crop_z_m[0]) / n_rows
    above = min(hz, int(math.floor(acquisition.crop_z_m[0] / pitch + 1e-9)))
    grown = dataclasses.replace(acquisition, pixel_size_m=pitch,
                                crop_z_m=(acquisition.crop_z_m[0] - above * pitch, acquisition.crop_z_m[1] + hz * pitch))
    grid = image_grid(probe, grown, angles, xd.fs)
    col = len(grid.x) // 2
    kc = 2 * np.pi * xd.fc / xd.c
    dz = (np.arange(-hz, hz + 1) * step)[:, None]
    factor = np.ones((len(rows), 1), np.complex128)
    if elevation:
        elevation_factors(kc, np.zeros(len(rows)), z[rows][:, None], xd.inv_focus, xd.height,
                          *band_table(xd, 0.0, float(grid.z[-1])), factor, np.empty((len(rows), 1)))
    all_coupled = np.ones(len(xd.element_x))
    kernels = []
    for row, f_on in zip(rows + above, factor[:, 0]):
        point = np.array([[grid.x[col], 0.0, grid.z[row]]])
        iq = fast_iq(xd, point, np.ones(1), np.asarray(angles), grid, elevation, acquisition.receive_f_number,
                     all_coupled)
        r0, r1 = max(0, row - hz), min(len(grid.z), row + hz + 1)
        c0, c1 = max(0, col - hx), min(len(grid.x), col + hx + 1)
        patch = np.zeros((2 * hz + 1, 2 * hx + 1), np.complex128)
        patch[r0 - row + hz: r1 - row + hz, c0 - col + hx: c1 - col + hx] = beamform(
            xd, iq, grid, rows=slice(r0, r1), cols=slice(c0, c1), receive_apodization=receive_apodization)
        kernels.append(patch * np.exp(-2j * kc * dz) / np.conj(f_on) ** 2)
    shape = (n_rows + 2 * hz, len(acquisition.x_m) + 2 * hx)
    # kernel k takes the scatterers between its neighbours' depths (the ends: all beyond), in padded rows
    # (u = row + hz; bilinear binning reaches one row further)
    first = np.concatenate([[0], rows[:-1] + hz])
    stop = np.concatenate([rows[1:] + hz + 2, [shape[0]]]).clip(max=shape[0])
    strips = np.stack([first, stop], axis=1)
    fft_shape = (scipy.fft.next_fast_len(int(np.max(stop - first)) + 2 * hz),
                 scipy.fft.next_fast_len(shape[1] + 2 * hx))
    spectra = scipy.fft.fft2(np.array(kernels), fft_shape).astype(np.complex64)
    return PsfBank(depths=z[rows], half_size=(hz, hx), shape=shape, strips=strips, spectra=spectra)


@functools.lru_cache(maxsize=8)
def _in_plane_elevation(xd: Transducer, max_depth_m: float):
    """Elevation factor and group path at y = 0 on a uniform 5 um depth grid (once per run): in the imaging
    plane they depend on depth alone, and are smooth enough there for linear interpolation. Returns the
    grid's start and step and a (D, 2) complex table of (factor, group path)."""
    step = 5e-6
    depth = np.arange(xd.small_distance, max_depth_m + 1e-3, step)
    factor, path = np.empty((len(depth), 1), np.complex128), np.empty((len(depth), 1))
    elevation_factors(2 * np.pi * xd.fc / xd.c, np.zeros(len(depth)), depth[:, None], xd.inv_focus,
                      xd.height, *band_table(xd, 0.0, float(depth[-1])), factor, path)
    return float(depth[0]), step, np.column_stack([factor[:, 0], path[:, 0]])


def coupling_weight(xd: Transducer, pos, angles, f_number: float, coupled) -> np.ndarray:
    """Coupled share (N,) of each scatterer's transmit (complex, averaged over the transmits) times the
    coupled share of the receive elements its f-number aperture holds."""
    runs = coupled_runs(coupled)
    if not runs:
        return np.zeros(len(pos))
    n_el = len(xd.element_x)
    reach = pos[:, 2] / (2 * f_number) if f_number > 0 else np.full(len(pos), np.inf)
    e_lo, e_hi = xd.elements_within(pos[:, 0], reach)
    nearest = np.minimum(xd.elements_below(pos[:, 0]), n_el - 1)
    # a scatterer too shallow for any element's aperture takes the coupling of the element above it
    e_lo, e_hi = np.where(e_hi > e_lo, e_lo, nearest), np.where(e_hi > e_lo, e_hi, nearest + 1)
    count = np.concatenate([[0.0], np.cumsum(coupled)])
    receive = (count[e_hi] - count[e_lo]) / (e_hi - e_lo)
    # The transmit share (Fresnel integrals per transmit, most of a tilted frame's imaging) only of the
    # scatterers some coupled element hears: the rest echo nothing, whatever reaches them.
    heard = np.flatnonzero(receive)
    depth = np.maximum(np.hypot(pos[heard, 2], pos[heard, 1]), xd.small_distance)
    lo, hi = run_edges(xd, [(0, n_el - 1)] + runs)  # the whole array's edges first
    edges, which = np.unique(np.concatenate([lo, hi]), return_inverse=True)
    which_lo, which_hi = which[:len(lo)], which[len(lo):]
    transmit = np.zeros(len(pos), complex)
    shares = np.empty(len(heard), complex)
    transmit_shares(pos[heard, 0], depth, np.sin(angles), np.cos(angles), 2 * np.pi * xd.fc / xd.c, edges,
                    which_lo[0], which_hi[0], which_lo[1:], which_hi[1:], shares)
    transmit[heard] = shares
    return transmit * receive


def preview_image(xd: Transducer, pos, rc, probe, acquisition, angles, elevation, attenuation,
                  receive_apodization, coupled):
    """Complex compounded image (H, W) on the acquisition's grid."""
    bank = _psf_bank(probe, acquisition, tuple(angles), elevation, attenuation, receive_apodization)
    (hz, hx), shape, n_k = bank.half_size, bank.shape, len(bank.depths)
    x, z = acquisition.x_m, acquisition.z_m
    if len(pos) == 0:
        return np.zeros((len(z), len(x)), np.complex128)
    step = acquisition.pixel_size_m
    kc = 2 * np.pi * xd.fc / xd.c
    # off the imaging plane the echo travels the 3-D path, scaled and phase-shifted by the elevation
    # factor (two-way; the PSF bank holds none) and delayed by its group delay relative to the in-plane point
    depth, weight = path_and_weight(np.ascontiguousarray(pos, dtype=float), np.asarray(rc, dtype=float), kc,
                                    xd.small_distance)
    if not coupled.all():
        weight = weight * coupling_weight(xd, pos, angles, acquisition.receive_f_number, coupled)
    if elevation:
        in_plane = np.maximum(pos[:, 2], xd.small_distance)
        f_off, d_off = np.empty((len(pos), 1), np.complex128), np.empty((len(pos), 1))
        elevation_factors(kc, pos[:, 1].copy(), depth[:, None], xd.inv_focus, xd.height,
                          *band_table(xd, float(np.max(np.abs(pos[:, 1]))), float(np.max(depth))), f_off, d_off)
        table_start, table_step, table = _in_plane_elevation(xd, float(acquisition.crop_z_m[1]))
        # The table is uniform: index arithmetic instead of np.interp's binary search (10x faster here).
        where = np.clip((in_plane - table_start) / table_step, 0, len(table) - 1.000001)
        below = where.astype(np.int64)
        frac = where - below
        d_on = (table[below, 1] * (1 - frac) + table[below + 1, 1] * frac).real
        weight = weight * np.conj(f_off[:, 0] * in_plane / depth) ** 2
        depth = depth + d_off[:, 0] - d_on
    u = (depth - z[0]) / step + hz
    v = (pos[:, 0] - x[0]) / step + hx
    inside = (u >= 0) & (u < shape[0] - 1) & (v >= 0) & (v < shape[1] - 1) & (pos[:, 2] >= 0)
    u, v, weight, depth = u[inside], v[inside], weight[inside], depth[inside]
    # each scatterer is split between the two PSF depths around it and the four pixels around it; each
    # depth's strip is convolved with its PSF and added where it lies (overlap-add along depth)
    kz = np.interp(depth, bank.depths, np.arange(n_k))
    strips = np.zeros((n_k, int(np.max(bank.strips[:, 1] - bank.strips[:, 0])), shape[1]), np.complex128)
    bin_on_psf_strips(u, v, kz, weight.astype(np.complex128), bank.strips[:, 0].copy(), strips)
    fft_shape = bank.spectra.shape[1:]
    occupied = np.flatnonzero(np.any(strips, axis=(1, 2)))
    # All occupied strips in one batched transform: a third cheaper than one transform per strip.
    spectra = scipy.fft.fft2(strips[occupied].astype(np.complex64), fft_shape, axes=(1, 2), workers=worker_threads())
    spectra *= bank.spectra[occupied]
    convolved = scipy.fft.ifft2(spectra, axes=(1, 2), overwrite_x=True, workers=worker_threads())
    image = np.zeros((len(z), len(x)), np.complex128)
    for k, conv in zip(occupied, convolved):
        first = int(bank.strips[k, 0])
        # conv row i is padded row i - hz + first, image row i - 2 hz + first
        lo, hi = max(0, first - 2 * hz), min(len(z), first - 2 * hz + fft_shape[0])
        image[lo:hi] += conv[lo - first + 2 * hz: hi - first + 2 * hz, 2 * hx: 2 * hx + len(x)]
    return image
