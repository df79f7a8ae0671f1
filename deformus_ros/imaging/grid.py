"""Grid and time window: the transmit-dependent beamforming geometry of the acquisition's fixed pixel grid
(built once per run), the plane-wave arrival times, and the time window the simulation must cover.

Time zero is the first element's firing; plane-wave delays are x_e sin(theta) / c less their minimum.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from ..scene import Acquisition, Probe
from .grid_kernels import first_arrival_paths
from .transducer import Transducer, pulse_support, transducer


@dataclass(frozen=True)
class Grid:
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
    """First arrival of the plane wave steered by `angle` at (x, z) from the whole array's continuous
    aperture (`grid_kernels.first_arrival_path`)."""
    s, co = math.sin(angle), math.cos(angle)
    offset = float(xd.steering_origin_m(s))
    x, z = np.broadcast_arrays(np.asarray(x, float), np.asarray(z, float))
    path = np.empty(x.size)
    first_arrival_paths(np.ascontiguousarray(x).reshape(-1), np.ascontiguousarray(z).reshape(-1), s, co,
                        offset, float(xd.element_x[0]), float(xd.element_x[-1]), path)
    return path.reshape(x.shape) / xd.c


@functools.lru_cache(maxsize=8)
def image_grid(probe: Probe, acquisition: Acquisition, angles: tuple, fs_hz: float) -> Grid:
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


def within_reach(xd: Transducer, pos, rc, angles, grid: Grid):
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
    keep = earliest - pulse_support(xd) <= grid.t_first + grid.n_samples / xd.fs
    return np.ascontiguousarray(pos[keep]), rc[keep]


def echo_spans(xd: Transducer, pos, angles):
    """Per element, an upper bound of the last echo's arrival (the last-firing element's edge wave
    included) and the earliest arrival (E,) each."""
    d_el = np.sqrt((pos[:, None, 0] - xd.element_x[None, :]) ** 2 + pos[:, None, 1] ** 2 + pos[:, None, 2] ** 2)
    transmit_last = float(xd.plane_wave_delays(angles).max()) + (d_el.max(axis=1) + xd.element_width) / xd.c
    last = np.max(transmit_last[:, None] + (d_el + xd.element_width) / xd.c, axis=0)
    first = np.min(d_el, axis=0) * (1 + np.min(np.cos(angles))) / xd.c
    return last, first


def alias_free_period(xd: Transducer, pos, angles, read_first, read_last) -> float:
    """The shortest period of the frequency sampling for which no echo's periodic copy lands where the
    signals are read: read_first/read_last (E,) the time range each element's signal is read over."""
    support = pulse_support(xd)
    last, first = echo_spans(xd, pos, angles)
    return float(max(np.max(last - read_first), np.max(read_last - first), 0.0)) + 2 * support
