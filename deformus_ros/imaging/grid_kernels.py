"""Numba kernels of the grid and time window: the first arrival of a steered plane wave, shared by the
beamforming grid (`grid.py`) and the fast model's transmit (`fast_kernels.py`) so both read one formula."""
from __future__ import annotations

import math

import numba


@numba.njit(cache=True, nogil=True)
def first_arrival_path(x, z, s, co, offset, lo, hi):
    """c x the first arrival at (x, z) of the plane wave steered by theta (s = sin, co = cos) from a
    continuous aperture lo..hi: the envelope of its wavelets (min over the aperture of delay + distance), i.e.
    the plane front inside the insonified zone and the edge's circular wave outside it, as DASMTX computes
    it. offset: the steering delay's origin times c (the whole array's, whatever the aperture)."""
    foot = x - z * s / co
    if lo <= foot <= hi:
        return x * s + z * co - offset
    edge = min(max(foot, lo), hi)
    return edge * s - offset + math.hypot(x - edge, z)


@numba.njit(cache=True, nogil=True)
def first_arrival_paths(x, z, s, co, offset, lo, hi, out):
    """first_arrival_path at every point of the flat arrays x, z -> out."""
    for i in range(x.shape[0]):
        out[i] = first_arrival_path(x[i], z[i], s, co, offset, lo, hi)
