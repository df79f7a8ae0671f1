"""Numba kernel of the PSF preview model (see `preview.py`)."""
from __future__ import annotations

import math

import numba


@numba.njit(cache=True, nogil=True)
def bin_on_psf_grids(u, v, kz, weight, grids):
    """Split each scatterer's complex weight between the two PSF depths around it (kz: fractional index)
    and the four pixels around (u, v), accumulating into grids (K, H, W). Serial: a fixed summation order
    keeps frames bit-identical."""
    n_k = grids.shape[0]
    for i in range(u.shape[0]):
        iu, iv = int(math.floor(u[i])), int(math.floor(v[i]))
        fu, fv = u[i] - iu, v[i] - iv
        k_lo = min(int(math.floor(kz[i])), n_k - 1)
        fk = kz[i] - k_lo
        for k, wk in ((k_lo, 1.0 - fk), (k_lo + 1, fk)):
            if k >= n_k or wk == 0.0:
                continue
            w = weight[i] * wk
            grids[k, iu, iv] += w * (1 - fu) * (1 - fv)
            grids[k, iu, iv + 1] += w * (1 - fu) * fv
            grids[k, iu + 1, iv] += w * fu * (1 - fv)
            grids[k, iu + 1, iv + 1] += w * fu * fv
