"""B-mode and calibration: log compression against a fixed reference level, with the scene's gain and
time-gain compensation, as a scanner displays it.

Reference level (0 dB): the mean envelope of fully developed speckle of unit echogenicity (N(0, 1)
amplitudes) at REFERENCE_DENSITY_PER_M3 scatterers per m^3, at the elevation focus, without attenuation, in
the preset's own model. It is computed once per run from the model's point-spread function: for
independent scatterers the mean intensity is n times the PSF's energy integrated over the volume
(|h|^2 summed over the image plane for points across the elevation, by Gauss-Legendre quadrature;
Rayleigh mean envelope sqrt(pi I / 4)).

Display: level(z, x) = 20 log10(envelope / reference) + gain_dB + TGC(z) [dB]; a pixel is
255 (level - WHITE_LEVEL_DB + DR) / DR clipped to [0, 255], so the reference speckle shows
WHITE_LEVEL_DB below white (grey 127 at DR 40 dB) in every frame of a run. Per-frame normalisation
(the pymust `bmode`, the brightest pixel white) is an option.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..scene import Acquisition, Probe

REFERENCE_DENSITY_PER_M3 = 20e9  # 20 scatterers / mm^3, the paper's compromise and the default scene's
WHITE_LEVEL_DB = 20.0  # white is this far above the reference level
CALIBRATION_HALF_SIZE_M = (2.0e-3, 3.0e-3)  # (axial, lateral) half-size of the PSF window integrated
CALIBRATION_GAUSS_POINTS = 8  # point scatterers per part of the elevation integral
UNFOCUSED_CALIBRATION_DEPTH_M = 20e-3  # where an unfocused element is calibrated


def calibration_depth(probe: Probe) -> float:
    """The depth at which the reference level is defined: the elevation focus (20 mm when unfocused), no
    deeper than the probe images."""
    focus = probe.elevation_focus_m if math.isfinite(probe.elevation_focus_m) else UNFOCUSED_CALIBRATION_DEPTH_M
    return min(focus, probe.imaging_depth_m - CALIBRATION_HALF_SIZE_M[0])


def calibration_acquisition(probe: Probe, acquisition: Acquisition) -> Acquisition:
    """The acquisition on a small window around the calibration depth on the axis (same transmits,
    pixels, f-number)."""
    z = calibration_depth(probe)
    hz, hx = CALIBRATION_HALF_SIZE_M
    return dataclasses.replace(acquisition, crop_x_m=(-hx, hx), crop_z_m=(max(0.0, z - hz), z + hz))


def speckle_reference_level(point_image, probe: Probe, acquisition: Acquisition, elevation: bool) -> float:
    """Mean envelope of unit-echogenicity speckle at REFERENCE_DENSITY_PER_M3 at the calibration depth.
    point_image(acquisition, position (3,)) -> complex image of one unit scatterer, without attenuation.
    Without elevation (2-D), the scatterers of the elevation slab are all in the plane: the density per
    area is the density times the slab's thickness."""
    acq = calibration_acquisition(probe, acquisition)
    z = calibration_depth(probe)
    pixel_area = acq.pixel_size_m ** 2

    # Speckle has scatterers at every sub-pixel position, and a sampled PSF's energy depends on where the
    # point falls between pixels (most for the binned preview): average two axial positions a quarter
    # pixel either side of a pixel centre, a quarter pixel off the lateral centre.
    centre_x = acq.x_m[np.argmin(np.abs(acq.x_m))] + acq.pixel_size_m / 4
    centre_z = acq.z_m[np.argmin(np.abs(acq.z_m - z))]
    offsets_z = centre_z + np.array([-1, 1]) * acq.pixel_size_m / 4

    def plane_energy(y):
        return float(np.mean([np.sum(np.abs(point_image(acq, np.array([centre_x, y, zz]))) ** 2)
                              for zz in offsets_z])) * pixel_area

    if not elevation:
        return math.sqrt(math.pi / 4 * REFERENCE_DENSITY_PER_M3 * acquisition.elevation_slab_m * plane_energy(0.0))
    # |h| is even in y: integrate over y >= 0 and double. Gauss-Legendre over the main lobe of the elevation
    # beam (first null ~ lambda z / H at the focus) and over the rest of the element's height apart.
    height = probe.element_height_m
    first_null = min(height, 2 * acquisition.speed_of_sound_m_s / probe.center_frequency_hz * z / height)
    nodes, weights = np.polynomial.legendre.leggauss(CALIBRATION_GAUSS_POINTS)
    integral = 0.0
    for lo, hi in ((0.0, first_null), (first_null, height)):
        if hi > lo:
            ys = lo + (nodes + 1) * (hi - lo) / 2
            integral += (hi - lo) / 2 * float(np.dot(weights, [plane_energy(y) for y in ys]))
    return math.sqrt(math.pi / 4 * REFERENCE_DENSITY_PER_M3 * 2 * integral)


def time_gain_db(acquisition: Acquisition, z_m: np.ndarray) -> np.ndarray:
    """The TGC curve at depths z_m: linear between its points, constant beyond its ends."""
    return np.interp(z_m, acquisition.tgc_depths_m, acquisition.tgc_gains_db)


def display_level_db(envelope: np.ndarray, z_m: np.ndarray, acquisition: Acquisition,
                     reference_level: float) -> np.ndarray:
    """20 log10(envelope / reference) + gain + TGC, per pixel (-inf where the envelope is zero)."""
    with np.errstate(divide="ignore"):
        level = 20 * np.log10(envelope / reference_level)
    return level + (acquisition.gain_db + time_gain_db(acquisition, z_m))[:, None]


def log_compress(level_db: np.ndarray, dynamic_range_db: float, white_db: float) -> np.ndarray:
    """255 (level - white + DR) / DR, clipped to [0, 255], truncated to uint8 (pymust's bmode mapping)."""
    gray = 255 * (level_db - white_db + dynamic_range_db) / dynamic_range_db
    return np.clip(gray, 0, 255).astype(np.uint8)


def bmode_image(envelope: np.ndarray, z_m: np.ndarray, acquisition: Acquisition,
                reference_level: float) -> np.ndarray:
    """The displayed frame (uint8): against the fixed reference level, or against the frame's brightest
    pixel when acquisition.normalize_per_frame. A zero envelope is black."""
    level = display_level_db(envelope, z_m, acquisition, reference_level)
    if acquisition.normalize_per_frame:
        peak = float(np.max(level)) if level.size else -np.inf
        if peak == -np.inf:
            return np.zeros(envelope.shape, np.uint8)
        return log_compress(level, acquisition.dynamic_range_db, peak)
    return log_compress(level, acquisition.dynamic_range_db, WHITE_LEVEL_DB)
