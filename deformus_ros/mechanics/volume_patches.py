"""Stage A: volume patches, the anti-locking of linear tetrahedra.

A linear tetrahedron has one volume change, and a mesh has about five and a half elements per node: holding
every element's volume costs more constraints than a nearly incompressible solid has unknowns to meet them,
so P1 locks. At the phantom's nu = 0.45 (lambda = 9 mu) the default mesh, each element its own volume, presses
6 % too stiffly and squeezes the lumen 7 % too little against converged quadratic elements (README, "FEM mesh
levels").

The volumetric term is therefore taken over patches of a few face-neighbouring elements of one material
(the F-bar-patch idea: de Souza Neto, Pires and Owen, Int. J. Numer. Meth. Eng. 62 (2005) 353-383): the
linear model's energy is

    sum_elements V_e mu eps:eps  +  sum_patches V_P lambda/2 theta_P^2,   theta_P = (1/V_P) integral_P div u,

and the neo-Hookean model's (`hyperelastic.py`) uses the patch's volume ratio J_P = (deformed volume) /
(reference volume) in place of each element's J in its lambda term. With four elements a patch there are
about 2.2 unknowns per volume constraint, and the default mesh comes within 1-2 % in force and 4 % in lumen
squeeze of quadratic elements, for a sparser system than theirs. A homogeneous strain gives every element
and patch the same volume change, so uniform states (the closed-form tests) are unchanged.
"""
from __future__ import annotations

import numba
import numpy as np
import scipy.sparse as sp

from .mesh import barycentric_gradients, tet_faces


def volume_patches(tets: np.ndarray, labels: np.ndarray, elements_per_patch: int) -> np.ndarray:
    """The patch (M,) of each tetrahedron (M x 4 vertex indices, first four columns used; `labels` its
    material): grown breadth-first over shared faces from the lowest unassigned element until it holds
    `elements_per_patch`, within one material; an element left alone joins its smallest neighbouring patch of
    the same material. A pure function of the mesh, so the same mesh always gives the same patches."""
    if elements_per_patch < 1:
        raise ValueError(f"elements_per_patch: got {elements_per_patch}, expected >= 1")
    if elements_per_patch == 1:
        return np.arange(len(tets))
    neighbours = _face_neighbours(np.asarray(tets)[:, :4])
    patch = _grow_patches(neighbours, np.asarray(labels, dtype=np.int64), elements_per_patch)
    return np.unique(patch, return_inverse=True)[1].astype(np.int64)


def _face_neighbours(tets: np.ndarray) -> np.ndarray:
    """(M, 4) the element across each face, -1 on the boundary."""
    m = len(tets)
    faces = tet_faces(tets).astype(np.int64)
    n = int(tets.max()) + 1
    code = (faces[:, 0] * n + faces[:, 1]) * n + faces[:, 2]
    order = np.argsort(code, kind="stable")
    shared = np.flatnonzero(code[order][1:] == code[order][:-1])
    first, second = order[shared], order[shared + 1]  # (face slot k * m + element)
    neighbours = np.full((m, 4), -1, dtype=np.int64)
    neighbours[first % m, first // m] = second % m
    neighbours[second % m, second // m] = first % m
    return neighbours


@numba.njit(cache=True)
def _grow_patches(neighbours, labels, target):
    m = len(labels)
    patch = np.full(m, -1, dtype=np.int64)
    size = np.zeros(m, dtype=np.int64)
    members = np.empty(target, dtype=np.int64)
    count = 0
    for seed in range(m):
        if patch[seed] >= 0:
            continue
        patch[seed], members[0], n = count, seed, 1
        k = 0
        while k < n and n < target:
            for j in neighbours[members[k]]:
                if j >= 0 and patch[j] < 0 and labels[j] == labels[seed] and n < target:
                    patch[j] = count
                    members[n] = j
                    n += 1
            k += 1
        size[count] = n
        count += 1
    for e in range(m):
        if size[patch[e]] != 1:
            continue
        best = -1
        for j in neighbours[e]:
            if j >= 0 and labels[j] == labels[e] and patch[j] != patch[e]:
                if best < 0 or size[patch[j]] < size[patch[best]]:
                    best = j
        if best >= 0:
            size[patch[e]] -= 1
            patch[e] = patch[best]
            size[patch[best]] += 1
    return patch


def patch_lame_lambda(points_m: np.ndarray, tets: np.ndarray, lame_lambda_pa: np.ndarray,
                      patch: np.ndarray) -> np.ndarray:
    """(patches,) each patch's lambda: its elements' (M,), volume-weighted (one value within a patch)."""
    _, volume = barycentric_gradients(points_m, tets)
    n_patches = int(patch.max()) + 1
    return np.bincount(patch, lame_lambda_pa * volume, n_patches) / np.bincount(patch, volume, n_patches)


def volume_constraint(points_m: np.ndarray, tets: np.ndarray, point_dofs: np.ndarray, patch: np.ndarray,
                      patch_lambda_pa: np.ndarray) -> sp.csr_matrix:
    """G (patches x DOFs) with the lambda term's stiffness G^T G = D^T diag(lambda_P / V_P) D of linear
    tetrahedra: row P of D is integral_P div N over the patch (`patch`, per element), V_P its volume, and G
    = diag(sqrt(lambda_P / V_P)) D. The scaling also makes G the constraint block of the mixed form
    [[K_shear, G^T], [G, -I]], whose pressure unknowns each carry a unit diagonal."""
    gradients, volume = barycentric_gradients(points_m, tets)
    n_dofs, n_patches = int(point_dofs.max()) + 1, int(patch.max()) + 1
    scale = np.sqrt(patch_lambda_pa / np.bincount(patch, volume, n_patches))
    return sp.csr_matrix(((scale[patch][:, None, None] * volume[:, None, None] * gradients).ravel(),
                          (np.repeat(patch, 12), point_dofs[tets[:, :4]].ravel())), shape=(n_patches, n_dofs))
