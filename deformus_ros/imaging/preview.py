"""The PSF preview model: the compounded point-spread function of the fast model at a few depths (per
run), convolved (FFT) with the scatterers binned bilinearly on the image grid, each weighted by its
elevation factor and placed at its 3-D path; shift-invariant laterally.

Coupling: an uncoupled part of the aperture scales each scatterer's echo by the coupled share of its
transmit (the Fresnel sum over the coupled runs against the whole aperture's, averaged over the transmits)
and of its receive aperture; the PSF's shape stays the whole aperture's.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import scipy.fft

from ..scene import Acquisition, Probe
from .beamforming import beamform
from .fast import coupled_runs, fast_iq, transmit_aperture
from .grid import image_grid
from .preview_kernels import bin_on_psf_grids
from .transducer import Transducer, transducer, worker_threads
from .transducer_kernels import elevation_factors

PREVIEW_DEPTHS = 8  # depths at which the preview's point-spread function is sampled
PREVIEW_HALF_SIZE_M = (1.2e-3, 2.0e-3)  # (axial, lateral) half-size of the preview PSF patch


@functools.lru_cache(maxsize=8)
def _psf_bank(probe: Probe, acquisition: Acquisition, angles: tuple, elevation: bool, attenuation: bool,
              receive_apodization: str):
    """Compounded point-spread functions of the fast model for a point on the axis of the crop (y = 0) at
    PREVIEW_DEPTHS depths, demodulated axially by exp(-2 i kc dz) so that they are smooth (baseband).
    Returns the depths (K,), the kernels' half-sizes (hz, hx), the padded image shape they convolve and
    their 2-D spectra (K, ...) at the FFT size of that linear convolution."""
    xd = transducer(probe, acquisition, attenuation=attenuation)
    grid = image_grid(probe, acquisition, angles, xd.fs)
    step = acquisition.pixel_size_m
    hz, hx = (int(math.ceil(h / step)) for h in PREVIEW_HALF_SIZE_M)
    col = len(grid.x) // 2
    rows = np.unique(np.round(np.linspace(hz, len(grid.z) - 1 - hz, PREVIEW_DEPTHS)).astype(int)
                     .clip(0, len(grid.z) - 1))
    kc = 2 * np.pi * xd.fc / xd.c
    dz = (np.arange(-hz, hz + 1) * step)[:, None]
    all_coupled = np.ones(len(xd.element_x))
    kernels = []
    for row in rows:
        point = np.array([[grid.x[col], 0.0, grid.z[row]]])
        iq = fast_iq(xd, point, np.ones(1), np.asarray(angles), grid, elevation, acquisition.receive_f_number,
                     all_coupled)
        r0, r1 = max(0, row - hz), min(len(grid.z), row + hz + 1)
        c0, c1 = max(0, col - hx), min(len(grid.x), col + hx + 1)
        patch = np.zeros((2 * hz + 1, 2 * hx + 1), np.complex128)
        patch[r0 - row + hz: r1 - row + hz, c0 - col + hx: c1 - col + hx] = beamform(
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
    elevation_factors(2 * np.pi * xd.fc / xd.c, np.zeros(len(depth)), depth[:, None], xd.inv_focus,
                      xd.height, factor, path)
    return float(depth[0]), step, np.column_stack([factor[:, 0], path[:, 0]])


def coupling_weight(xd: Transducer, pos, angles, f_number: float, coupled) -> np.ndarray:
    """Coupled share (N,) of each scatterer's transmit (complex, averaged over the transmits) times the
    coupled share of the receive elements its f-number aperture holds."""
    runs = coupled_runs(coupled)
    if not runs:
        return np.zeros(len(pos))
    depth = np.maximum(np.hypot(pos[:, 2], pos[:, 1]), xd.small_distance)
    whole = transmit_aperture(xd, pos[:, 0], depth, angles, [(0, len(xd.element_x) - 1)]).sum(axis=1)
    part = transmit_aperture(xd, pos[:, 0], depth, angles, runs).sum(axis=1)
    transmit = np.divide(part, whole, out=np.zeros(len(pos), complex), where=np.abs(whole) > 0)
    n_el = len(xd.element_x)
    reach = pos[:, 2] / (2 * f_number) if f_number > 0 else np.full(len(pos), np.inf)
    e_lo = np.searchsorted(xd.element_x, pos[:, 0] - reach, side="left")
    e_hi = np.searchsorted(xd.element_x, pos[:, 0] + reach, side="right")
    nearest = np.clip(np.searchsorted(xd.element_x, pos[:, 0]), 0, n_el - 1)
    # a scatterer too shallow for any element's aperture takes the coupling of the element above it
    e_lo, e_hi = np.where(e_hi > e_lo, e_lo, nearest), np.where(e_hi > e_lo, e_hi, nearest + 1)
    count = np.concatenate([[0.0], np.cumsum(coupled)])
    return transmit * (count[e_hi] - count[e_lo]) / (e_hi - e_lo)


def preview_image(xd: Transducer, pos, rc, probe, acquisition, angles, elevation, attenuation,
                  receive_apodization, coupled):
    """Complex compounded image (H, W) on the acquisition's grid."""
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
    if not coupled.all():
        weight = weight * coupling_weight(xd, pos, angles, acquisition.receive_f_number, coupled)
    if elevation:
        in_plane = np.maximum(pos[:, 2], xd.small_distance)
        f_off, d_off = np.empty((len(pos), 1), np.complex128), np.empty((len(pos), 1))
        elevation_factors(kc, pos[:, 1].copy(), depth[:, None], xd.inv_focus, xd.height, f_off, d_off)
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
    bin_on_psf_grids(u, v, kz, weight.astype(np.complex128), grids)
    total = np.zeros(fft_shape, np.complex64)
    for k in range(n_k):
        if np.any(grids[k]):
            total += scipy.fft.fft2(grids[k].astype(np.complex64), fft_shape, workers=worker_threads()) * kernel_spectra[k]
    full = scipy.fft.ifft2(total, workers=worker_threads())
    return full[2 * hz: 2 * hz + len(z), 2 * hx: 2 * hx + len(x)]
