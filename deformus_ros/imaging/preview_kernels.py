"""Numba kernels of the PSF preview model (see `preview.py`)."""
from __future__ import annotations

import math

import numba
import numpy as np

from .fast_kernels import cos_sin_turns, fresnel_integrals


@numba.njit(cache=True, nogil=True, parallel=True)
def path_and_weight(positions, reflectivity, kc, small_distance):
    """Each scatterer's 3-D distance to the array's line (clamped below `small_distance`) and its echo's
    complex weight there, reflectivity x exp(-2 i kc distance)."""
    n = positions.shape[0]
    depth = np.empty(n)
    weight = np.empty(n, np.complex128)
    for i in numba.prange(n):
        d = max(math.hypot(positions[i, 2], positions[i, 1]), small_distance)
        depth[i] = d
        cos_phase, sin_phase = cos_sin_turns(-kc * d / math.pi)  # phase -2 kc d
        weight[i] = complex(reflectivity[i] * cos_phase, reflectivity[i] * sin_phase)
    return depth, weight


@numba.njit(cache=True, nogil=True)
def bin_on_psf_strips(u, v, kz, weight, strip_first, strips):
    """Split each scatterer's complex weight between the two PSF depths around it (kz: fractional index)
    and the four pixels around (u, v) (padded image rows, columns), accumulating into the strip of each
    depth: strips (K, S, W), strip k holding padded rows strip_first[k] + s. Serial: a fixed summation
    order keeps frames bit-identical."""
    n_k = strips.shape[0]
    for i in range(u.shape[0]):
        iu, iv = int(math.floor(u[i])), int(math.floor(v[i]))
        fu, fv = u[i] - iu, v[i] - iv
        k_lo = min(int(math.floor(kz[i])), n_k - 1)
        fk = kz[i] - k_lo
        for k, wk in ((k_lo, 1.0 - fk), (k_lo + 1, fk)):
            if k >= n_k or wk == 0.0:
                continue
            w = weight[i] * wk
            r = iu - strip_first[k]
            strips[k, r, iv] += w * (1 - fu) * (1 - fv)
            strips[k, r, iv + 1] += w * (1 - fu) * fv
            strips[k, r + 1, iv] += w * fu * (1 - fv)
            strips[k, r + 1, iv + 1] += w * fu * fv


@numba.njit(cache=True, nogil=True, parallel=True)
def transmit_shares(x, depth, sines, cosines, k, edges, whole_lo, whole_hi, run_lo, run_hi, out):
    """The coupled share of each point's transmit (N,), averaged over the plane waves (sines, cosines):
    sum_a part_a / sum_a whole_a, whole_a the stationary-phase aperture factor of the whole array and part_a
    that of its coupled runs, each the Fresnel integrals across its edges (`fast.plane_wave_transmit`).
    `edges` are the distinct aperture edges, x metres; the whole array's are edges[whole_lo], edges[whole_hi],
    run r's edges[run_lo[r]], edges[run_hi[r]]. A run that ends where the array does shares that edge's
    Fresnel integral with the whole array's, so each distinct edge is evaluated once per point and wave.
    A point whose whole-array factor sums to 0 gets 0."""
    n_edges, n_angles = edges.shape[0], sines.shape[0]
    tangents = sines / cosines
    # the Fresnel scale sqrt(k cos^3 / (pi depth)) as a wave's factor times a point's: no root per pair
    root_curvatures = np.sqrt(k / math.pi * cosines ** 3)
    for i in numba.prange(x.shape[0]):
        edge_args = np.empty(n_edges * n_angles)  # edge e, wave a at e * n_angles + a
        fresnel_c, fresnel_s = np.empty(edge_args.shape[0]), np.empty(edge_args.shape[0])
        root_inv_depth = 1.0 / math.sqrt(depth[i])
        for e in range(n_edges):
            for a in range(n_angles):
                foot = x[i] - depth[i] * tangents[a]
                edge_args[e * n_angles + a] = (edges[e] - foot) * root_curvatures[a] * root_inv_depth
        fresnel_integrals(edge_args, fresnel_c, fresnel_s)
        whole_c = whole_s = part_c = part_s = 0.0
        for a in range(n_angles):
            whole_c += fresnel_c[whole_hi * n_angles + a] - fresnel_c[whole_lo * n_angles + a]
            whole_s += fresnel_s[whole_hi * n_angles + a] - fresnel_s[whole_lo * n_angles + a]
            for r in range(run_lo.shape[0]):
                part_c += fresnel_c[run_hi[r] * n_angles + a] - fresnel_c[run_lo[r] * n_angles + a]
                part_s += fresnel_s[run_hi[r] * n_angles + a] - fresnel_s[run_lo[r] * n_angles + a]
        whole = complex(whole_c, whole_s)
        out[i] = complex(part_c, part_s) / whole if abs(whole) > 0 else 0j
