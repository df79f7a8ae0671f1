"""Beamforming: delay-and-sum of every transmit's I/Q on the fixed pixel grid, coherently compounded over
the transmits (pymust's plane-wave chain: rf2iq -> DASMTX with linear interpolation and a receive f-number ->
sum over transmits). The beamformer does not know which elements are coupled, as a scanner does not."""
from __future__ import annotations

import numpy as np

from .beamforming_kernels import delay_and_sum
from .grid import Grid
from .transducer import Transducer

RECEIVE_APODIZATIONS = ("rect", "hann")


def beamform(xd: Transducer, iq, grid: Grid, *, rows=slice(None), cols=slice(None),
             receive_apodization: str = "rect") -> np.ndarray:
    """Compounded complex image (H, W) of iq (E, A, T) on grid rows x cols. receive_apodization: "rect"
    (pymust DASMTX) or "hann" across the f-number aperture."""
    tx = np.ascontiguousarray(grid.tx_delay[:, rows, cols])
    rot = np.ascontiguousarray(grid.tx_rotation[:, rows, cols])
    z, x = grid.z[rows], grid.x[cols]
    out = np.empty((len(z), len(x)), np.complex128)
    delay_and_sum(iq, grid.t_first, xd.fs, 1 / xd.c, x, z, xd.element_x, tx, rot, grid.half_aperture[rows],
                  receive_apodization == "hann", 2 * np.pi * xd.fc, out)
    return out
