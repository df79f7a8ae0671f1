"""pymust's own plane-wave chain on given scatterers, for validating the reference preset (tests, bench):
per transmit SIMUS RF -> rf2iq -> DASMTX (linear interpolation, the acquisition's f-number) -> sum over
transmits, with the acquisition's sampling, sound speed and attenuation. Needs `pymust` (imported here only).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..scene import Acquisition


@dataclass(frozen=True)
class PymustTransmit:
    rf: np.ndarray  # (T, E) SIMUS RF
    n_fft: int  # pymust's irfft length (its RF is ours divided by it)
    fs_hz: float  # the RF's true sampling rate (pymust's frequency grid rounds fs)


@dataclass(frozen=True)
class PymustImage:
    transmits: list  # PymustTransmit per angle
    envelope: np.ndarray  # (H, W) |compounded I/Q| on the acquisition's grid
    simus_seconds: float
    beamform_seconds: float


def pymust_param(acquisition: Acquisition, probe_name: str = "L11-5v"):
    import pymust
    param = pymust.getparam(probe_name)
    param.fs = acquisition.sampling_factor * param.fc
    param.attenuation = acquisition.attenuation_db_cm_mhz
    param.c = acquisition.speed_of_sound_m_s
    return param


def pymust_rf(positions_m: np.ndarray, amplitudes: np.ndarray, acquisition: Acquisition, angle_rad: float,
              elevation: bool = True, coupled_elements: np.ndarray | None = None) -> PymustTransmit:
    """SIMUS RF of one plane wave (3-D with elevation, else pymust's 2-D simus). coupled_elements (E,) bool:
    the others transmit nothing (zero TXapodization) and their RF is zero."""
    import pymust
    param = pymust_param(acquisition)
    delays = pymust.txdelay(param, angle_rad)
    if coupled_elements is not None:
        param.TXapodization = np.asarray(coupled_elements, float)
    coords = (positions_m[:, 0], positions_m[:, 1], positions_m[:, 2]) if elevation else \
        (positions_m[:, 0], positions_m[:, 2])
    rf, spectrum = pymust.simus(*(v.reshape(1, -1) for v in (*coords, amplitudes)), delays, param.copy())
    if coupled_elements is not None:
        rf = rf * np.asarray(coupled_elements, float)[None, :]
    n_freq = spectrum.shape[0]
    n_fft = int(np.ceil(param.fs / 2 / param.fc * (n_freq - 1)))
    return PymustTransmit(rf=rf, n_fft=n_fft, fs_hz=n_fft * 2 * param.fc / (n_freq - 1))


def pymust_image(positions_m: np.ndarray, amplitudes: np.ndarray, acquisition: Acquisition) -> PymustImage:
    """The whole chain over the acquisition's steering angles, timed (SIMUS apart from rf2iq + DASMTX)."""
    import pymust
    param = pymust_param(acquisition)
    xx, zz = np.meshgrid(acquisition.x_m, acquisition.z_m)
    transmits, iq_sum, simus_s, das_s = [], 0, 0.0, 0.0
    for angle in acquisition.steering_angles_rad:
        t = time.perf_counter()
        transmit = pymust_rf(positions_m, amplitudes, acquisition, angle)
        simus_s += time.perf_counter() - t
        t = time.perf_counter()
        delays = pymust.txdelay(param, angle)
        das_param = param.copy()
        das_param.fnumber = acquisition.receive_f_number
        das = pymust.dasmtx(1j * np.array(transmit.rf.shape), xx, zz, delays, das_param, "linear")
        iq = pymust.rf2iq(transmit.rf, param.copy())
        iq_sum = iq_sum + (das @ iq.flatten(order="F")).reshape(xx.shape, order="F")
        das_s += time.perf_counter() - t
        transmits.append(transmit)
    return PymustImage(transmits=transmits, envelope=np.abs(iq_sum), simus_seconds=simus_s,
                       beamform_seconds=das_s)
