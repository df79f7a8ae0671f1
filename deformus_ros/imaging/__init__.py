"""Stage D: plane-wave B-mode images from scatterers (SIMUS-class physics), in three accuracy presets.

One module per physical step, as pymust has them, each with its numba kernels beside it:
`transducer` (probe, pulse, responses), `grid` (pixel grid, transmit arrivals, time window), `reference`
(SIMUS's frequency-domain model), `fast` (the narrow-band model), `preview` (PSF convolution),
`beamforming` (delay-and-sum, compounding), `bmode` (calibration and log compression); `pymust_chain`
runs pymust's own chain for validation.

Presets
- `reference`: SIMUS's frequency-domain sum with its spectra, sub-elements, directivity, obliquity,
  spreading, attenuation and elevation model, evaluated once per frame for all transmits. Compounded
  envelope (pymust's chain) ~0.9996 correlated with pymust's.
- `fast`: narrow-band transmit by stationary phase, SIMUS receive weights at fc, time-domain pulse
  superposition. Envelope correlation to `reference` ~0.95 on the paper configuration.
- `preview`: the compounded point-spread function of `fast` at a few depths, convolved with the binned
  scatterers. Correlation to `reference` ~0.91.

Conventions: SI units; probe frame (x lateral, y elevation, z depth); `envelope` is the compounded |I/Q| in
the preset's own linear units, not normalised; `reference_level` is the envelope of the calibrated 0 dB
(see `bmode`), so envelope / reference_level compares across presets and frames; `bmode` is the display.
Coupling: an element not coupled to the tissue neither transmits nor receives (zero apodisation both ways);
the beamformer is unaware of it, as a scanner's.
"""
from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import numpy as np

from ..scene import PRESETS, Acquisition, Probe
from .beamforming import RECEIVE_APODIZATIONS, beamform
from .bmode import bmode_image, speckle_reference_level
from .fast import fast_iq
from .grid import image_grid, within_reach
from .preview import preview_image
from .reference import reference_iq, reference_signals
from .transducer import transducer as _transducer


class ImagingError(RuntimeError):
    """A frame that cannot be imaged truthfully (non-finite inputs or result): refuse it, never show it."""


@dataclass(frozen=True)
class ImageResult:
    envelope: np.ndarray  # (H, W) float32, compounded |I/Q|, linear, the preset's own units
    bmode: np.ndarray  # (H, W) uint8, the calibrated display
    x_m: np.ndarray  # (W,) lateral pixel centres == acquisition.x_m
    z_m: np.ndarray  # (H,) depth pixel centres == acquisition.z_m, row 0 nearest the probe
    angles_rad: np.ndarray
    fs_hz: float
    reference_level: float  # envelope value of the calibrated 0 dB (unit-echogenicity speckle, see bmode)
    stage_seconds: dict


def transmit_angles(acquisition: Acquisition, compounding: bool = True) -> np.ndarray:
    """Steering angles; without compounding the single central wave (the middle of the steering range)."""
    if compounding:
        return acquisition.steering_angles_rad
    return np.array([(acquisition.steering_min_rad + acquisition.steering_max_rad) / 2])


def _require_finite(name: str, values: np.ndarray) -> None:
    bad = int(np.count_nonzero(~np.isfinite(values)))
    if bad:
        raise ImagingError(f"{name}: {bad} of {values.size} values are not finite (NaN or Inf)")


def _scatterers(positions_probe_m, amplitudes, elevation: bool):
    pos = np.array(positions_probe_m, dtype=float).reshape(-1, 3)
    rc = np.array(amplitudes, dtype=float).reshape(-1)
    if len(rc) != len(pos):
        raise ValueError(f"amplitudes: got {len(rc)}, expected one per scatterer ({len(pos)})")
    _require_finite("scatterer positions", pos)
    _require_finite("scatterer amplitudes", rc)
    if not elevation:
        pos[:, 1] = 0.0
    return np.ascontiguousarray(pos), rc


def _coupling(coupled_elements, n_elements: int) -> np.ndarray:
    """The coupling mask as 1.0 / 0.0 per element (all ones for None)."""
    if coupled_elements is None:
        return np.ones(n_elements)
    mask = np.asarray(coupled_elements)
    if mask.dtype != bool or mask.shape != (n_elements,):
        raise ValueError(f"coupled_elements: got {mask.dtype} array of shape {mask.shape}, expected a boolean "
                         f"mask of shape ({n_elements},) in array order (element 0 at the most negative x)")
    return mask.astype(float)


def _complex_image(preset, xd, pos, rc, probe, acquisition, angles, elevation, attenuation, receive_apodization,
                   coupled, seconds):
    """The compounded complex image (H, W) of one preset on the acquisition's grid."""
    t = time.perf_counter()
    grid = image_grid(probe, acquisition, tuple(angles), xd.fs)
    pos, rc = within_reach(xd, pos, rc, angles, grid)
    seconds["setup"] = time.perf_counter() - t
    if preset == "preview":
        t = time.perf_counter()
        image = preview_image(xd, pos, rc, probe, acquisition, angles, elevation, attenuation,
                              receive_apodization, coupled)
        seconds["psf_convolution"] = time.perf_counter() - t
        return image
    t = time.perf_counter()
    if preset == "reference":
        iq = reference_iq(xd, pos, rc, angles, grid, elevation, coupled)
    else:
        iq = fast_iq(xd, pos, rc, angles, grid, elevation, acquisition.receive_f_number, coupled)
    seconds["rf"] = time.perf_counter() - t
    t = time.perf_counter()
    image = beamform(xd, iq, grid, receive_apodization=receive_apodization, received=coupled > 0)
    seconds["beamform"] = time.perf_counter() - t
    return image


@functools.lru_cache(maxsize=16)
def reference_level(probe: Probe, acquisition: Acquisition, preset: str, angles: tuple, elevation: bool,
                    receive_apodization: str) -> float:
    """The calibrated 0 dB of this preset and run (see `bmode`), computed once per run."""
    xd = _transducer(probe, acquisition, attenuation=False)
    all_coupled = np.ones(len(xd.element_x))

    def point_image(acq, position):
        return _complex_image(preset, xd, position[None, :], np.ones(1), probe, acq, np.asarray(angles),
                              elevation, False, receive_apodization, all_coupled, {})

    return speckle_reference_level(point_image, probe, acquisition, elevation)


def simulate_image(positions_probe_m, amplitudes, probe: Probe, acquisition: Acquisition, preset=None, *,
                   elevation: bool = True, attenuation: bool = True, compounding: bool = True,
                   receive_apodization: str = "rect", coupled_elements=None) -> ImageResult:
    """B-mode image of scatterers (N, 3) in the probe frame with amplitudes (N,), on acquisition's grid.

    preset: reference | fast | preview (None: acquisition.preset). elevation=False ignores y (2-D SIMUS);
    attenuation=False drops attenuation; compounding=False uses the central plane wave only.
    receive_apodization: "rect" (pymust DASMTX) or "hann" across the f-number aperture.
    coupled_elements: boolean (n_elements,) in array order, False for an element that is not acoustically
    coupled to the tissue (it neither transmits nor receives); None: all coupled.
    Raises ImagingError when an input or the envelope is not finite.
    """
    preset = acquisition.preset if preset is None else preset
    if preset not in PRESETS:
        raise ValueError(f"preset: got {preset!r}, expected one of {PRESETS}")
    if receive_apodization not in RECEIVE_APODIZATIONS:
        raise ValueError(f"receive_apodization: got {receive_apodization!r}, expected one of {RECEIVE_APODIZATIONS}")
    coupled = _coupling(coupled_elements, probe.n_elements)
    angles = transmit_angles(acquisition, compounding)
    xd = _transducer(probe, acquisition, attenuation=attenuation)
    pos, rc = _scatterers(positions_probe_m, amplitudes, elevation)
    seconds = {}
    image = _complex_image(preset, xd, pos, rc, probe, acquisition, angles, elevation, attenuation,
                           receive_apodization, coupled, seconds)
    t = time.perf_counter()
    envelope = np.abs(image).astype(np.float32)
    _require_finite("envelope", envelope)
    level = reference_level(probe, acquisition, preset, tuple(angles), elevation, receive_apodization)
    bmode = bmode_image(envelope, acquisition.z_m, acquisition, level)
    seconds["envelope"] = time.perf_counter() - t
    return ImageResult(envelope=envelope, bmode=bmode, x_m=acquisition.x_m, z_m=acquisition.z_m,
                       angles_rad=angles, fs_hz=xd.fs, reference_level=level, stage_seconds=seconds)


def simulate_rf(positions_probe_m, amplitudes, probe: Probe, acquisition: Acquisition, angles_rad, *,
                elevation: bool = True, attenuation: bool = True, fs_hz: float | None = None,
                t_first: float = 0.0, n_samples: int | None = None, baseband: bool = False,
                coupled_elements=None) -> np.ndarray:
    """Reference-model RF (real, (A, T, E) as pymust's (T, E) per transmit) on t_first + n / fs, or the
    baseband I/Q (complex) when `baseband`. The RF equals n_fft x pymust's (pymust's irfft normalisation).
    n_samples=None: up to the last echo."""
    xd = _transducer(probe, acquisition, attenuation=attenuation, fs_hz=fs_hz)
    pos, rc = _scatterers(positions_probe_m, amplitudes, elevation)
    coupled = _coupling(coupled_elements, probe.n_elements)
    angles = np.atleast_1d(np.asarray(angles_rad, float))
    if len(pos) == 0:
        n = 1 if n_samples is None else n_samples
        return np.zeros((len(angles), n, len(xd.element_x)), np.complex64 if baseband else np.float32)
    sig = reference_signals(xd, pos, rc, angles, elevation, coupled, t_first, n_samples, baseband)
    return np.transpose(sig if baseband else sig.real, (1, 2, 0))


def warm_up(probe: Probe, acquisition: Acquisition, preset=None) -> float:
    """Compile every kernel the preset uses and build the per-run tables (grid delays, pulse table, PSF
    bank, reference level) on a three-scatterer input; returns the seconds it took."""
    t = time.perf_counter()
    z_mid = float(np.mean(acquisition.crop_z_m))
    points = np.array([[0.0, 0.0, z_mid], [1e-3, 5e-4, z_mid], [-1e-3, -5e-4, z_mid + 1e-3]])
    for elevation in (True, False):
        simulate_image(points, np.ones(3), probe, acquisition, preset, elevation=elevation)
    # a probe touching with part of its face: the coupled runs' kernels (preview's transmit share) too
    one_end = np.arange(probe.n_elements) < probe.n_elements // 2
    simulate_image(points, np.ones(3), probe, acquisition, preset, coupled_elements=one_end)
    return time.perf_counter() - t
