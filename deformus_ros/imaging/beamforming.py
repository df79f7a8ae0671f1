"""Beamforming: delay-and-sum of every transmit's I/Q on the fixed pixel grid, coherently compounded over
the transmits (pymust's plane-wave chain: rf2iq -> DASMTX with linear interpolation and a receive f-number ->
sum over transmits). It sums every element of the receive aperture, as a scanner does, but skips those
the caller says received nothing (an uncoupled element's I/Q is zero): no pixel changes, and a tilted probe's
frame costs in proportion to the elements that touch."""
from __future__ import annotations

import numba
import numpy as np

from .beamforming_kernels import delay_and_sum
from .grid import Grid
from .transducer import Transducer

RECEIVE_APODIZATIONS = ("rect", "hann")


def beamform(xd: Transducer, iq, grid: Grid, *, rows=slice(None), cols=slice(None),
             receive_apodization: str = "rect", received=None) -> np.ndarray:
    """Compounded complex image (H, W) of iq (E, A, T) on grid rows x cols. receive_apodization: "rect"
    (pymust DASMTX) or "hann" across the f-number aperture. received (E,) bool: False for an element whose
    I/Q is zero (None: all may have received)."""
    received = np.ones(len(xd.element_x), np.bool_) if received is None else np.asarray(received, np.bool_)
    tx = np.ascontiguousarray(grid.tx_delay[:, rows, cols])
    rot = np.ascontiguousarray(grid.tx_rotation[:, rows, cols])
    z, x = grid.z[rows], grid.x[cols]
    out = np.empty((len(z), len(x)), np.complex128)
    threads = numba.get_num_threads()
    interleaved = np.concatenate([np.arange(t, len(x), threads) for t in range(threads)]).astype(np.int64)
    delay_and_sum(iq, received, grid.t_first, xd.fs, 1 / xd.c, x, z, xd.element_x, tx, rot,
                  grid.half_aperture[rows], receive_apodization == "hann", 2 * np.pi * xd.fc, interleaved, out)
    return out
