"""Stage C, large strain: compressible neo-Hookean tissue, total Lagrangian, on the linear model's mesh.

Strain energy per reference volume (Bonet & Wood, "Nonlinear continuum mechanics for finite element
analysis", 2nd ed., Eq. 6.27):

    W(F) = mu/2 (tr(F^T F) - 3) - mu ln J + lambda/2 (ln J)^2,   J = det F,

with first Piola-Kirchhoff stress P = mu (F - F^-T) + lambda ln J F^-T. At F = I its tangent is Hooke's law
with the same Lame parameters, so the model agrees with the linear one at small strain and departs from it
as strain grows; W -> infinity as J -> 0, so no element can be squeezed through zero volume (a lumen filled
with a soft material cannot let opposite walls pass through each other).

The elements are the linear model's (P1, or P2 with a 4-point rule): the same mesh, DOF numbering and
volume patches (`volume_patches.py`). With patches, each patch's lambda term takes its volume ratio J_P (its
deformed over its reference volume) in place of each element's J:

    W_P = sum_e V_e [mu/2 (tr(F_e^T F_e) - 3) - mu ln J_e]  +  V_P lambda/2 (ln J_P)^2,

which linearises to the linear model's patch-averaged volume change, so the tangent at rest is its stiffness
and the linear stiffness' factorisation can precondition it. Elements are assembled patch by patch (an
element is its own patch for P2, each quadrature point then keeping its own lambda term). `evaluate` returns
the internal force, the tangent's values in a fixed CSR pattern (scattered by a precomputed map), the energy
and the smallest J of any quadrature point.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import scipy.sparse as sp

from .fields import P2_LOCAL_EDGES
from .mesh import barycentric_gradients

# 4-point rule, exact to degree 2 (Keast 1986): P2 gradients are linear, so K0 is integrated exactly.
_P2_RULE_A, _P2_RULE_B = 0.5854101966249685, 0.1381966011250105


@dataclass(frozen=True, eq=False)
class NeoHookean:
    n_dofs: int
    element_dofs: np.ndarray  # (M, 3 n_local) global DOFs of each element, (node, component) order
    shape_gradients: np.ndarray  # (M, Q, n_local, 3) d N / d X at each quadrature point
    weights_m3: np.ndarray  # (M, Q) reference volume each quadrature point stands for
    mu_pa: np.ndarray  # (M,)
    lambda_pa: np.ndarray  # (M,)
    patch_first: np.ndarray  # (N + 1,) patch p holds elements patch_first[p] <= e < patch_first[p + 1]
    patch_dof_first: np.ndarray  # (N + 1,) patch p's DOFs are patch_dofs[patch_dof_first[p]:...[p + 1]]
    patch_dofs: np.ndarray
    local_dofs: np.ndarray  # (M, 3 n_local) each element DOF's position in its patch's DOFs
    patch_volume: bool  # lambda term on each patch's volume ratio (P1, a patch of several elements); False: per point
    indptr: np.ndarray  # CSR pattern of the tangent (all DOFs, fixed ones included)
    indices: np.ndarray
    scatter_first: np.ndarray  # (N + 1,) patch p's (D_p x D_p) block goes to data[scatter[scatter_first[p]:..]]
    scatter: np.ndarray  # position of each patch-block entry in the CSR data

    def evaluate(self, displacement: np.ndarray, tangent: bool = True):
        """Internal force (n_dofs,), tangent CSR (or None), strain energy (J) and min J, for a displacement
        vector over all DOFs (n_dofs,)."""
        u = np.ascontiguousarray(displacement, dtype=float)
        data = np.zeros(len(self.indices) if tangent else 0)
        force = np.zeros(self.n_dofs)
        energy, min_j = _assemble(u, self, force, data, tangent)
        matrix = (sp.csr_matrix((data, self.indices, self.indptr), shape=(self.n_dofs, self.n_dofs))
                  if tangent else None)
        return force, matrix, energy, min_j

    def kernel_arguments(self) -> tuple:
        """The arrays `_assemble_range` reads, in its order."""
        return (self.element_dofs, self.shape_gradients, self.weights_m3, self.mu_pa, self.lambda_pa,
                self.patch_first, self.patch_dof_first, self.patch_dofs, self.local_dofs,
                self.patch_volume, self.scatter_first, self.scatter)


def neo_hookean(points_m: np.ndarray, element_points: np.ndarray, point_dofs: np.ndarray, order: int,
                young_pa: np.ndarray, poisson: np.ndarray, element_patch: np.ndarray | None = None) -> NeoHookean:
    """The model for a mesh: points (P x 3), elements (M x 4 or 10, P2 edges as `P2_LOCAL_EDGES`), each
    point's x, y, z DOF, per-element Young's modulus and Poisson ratio (the linear model's mu, lambda), and
    each element's volume patch (None: each its own; P1 only)."""
    young, poisson = np.asarray(young_pa, dtype=float), np.asarray(poisson, dtype=float)
    if order != 1 and element_patch is not None and len(np.unique(element_patch)) != len(element_patch):
        raise ValueError("element_patch: volume patches are for linear tetrahedra (order 1)")
    element_points = np.asarray(element_points)
    patch = np.arange(len(element_points)) if element_patch is None else np.asarray(element_patch, np.int64)
    # The model numbers its elements patch by patch, in space order (`_in_space_order`).
    patch = _in_space_order(patch, points_m[element_points[:, :4]].mean(axis=1))
    in_order = np.argsort(patch, kind="stable")
    element_points, patch = element_points[in_order], patch[in_order]
    young, poisson = young[in_order], poisson[in_order]
    grad_bary, volume = barycentric_gradients(points_m, element_points)
    if order == 1:
        gradients = grad_bary[:, None]
        weights = volume[:, None]
    else:
        rule = np.full((4, 4), _P2_RULE_B) + np.eye(4) * (_P2_RULE_A - _P2_RULE_B)
        per_point = []
        for bary in rule:
            d_shape = np.zeros((10, 4))  # d N_k / d lambda_j
            d_shape[:4] = np.diag(4 * bary - 1)
            for j, (a, b) in enumerate(P2_LOCAL_EDGES):
                d_shape[4 + j, a], d_shape[4 + j, b] = 4 * bary[b], 4 * bary[a]
            per_point.append(np.einsum("kj,mjc->mkc", d_shape, grad_bary))
        gradients = np.stack(per_point, axis=1)
        weights = np.repeat(volume[:, None] / 4, 4, axis=1)
    element_dofs = point_dofs[element_points].reshape(len(element_points), -1).astype(np.int64)
    n_dofs = int(point_dofs.max()) + 1
    patch_first = np.searchsorted(patch, np.arange(patch.max() + 2))
    patch_dof_first, patch_dofs, local_dofs = _patch_dofs(element_dofs, patch_first)
    indptr, indices = _pattern_rows(patch_dof_first, patch_dofs, n_dofs)
    scatter_first, scatter = _pattern_scatter(patch_dof_first, patch_dofs, indptr, indices)
    mu = young / (2 * (1 + poisson))
    lam = young * poisson / ((1 + poisson) * (1 - 2 * poisson))
    return NeoHookean(n_dofs, element_dofs, np.ascontiguousarray(gradients), np.ascontiguousarray(weights),
                      mu, lam, patch_first, patch_dof_first, patch_dofs, local_dofs,
                      order == 1, indptr, indices, scatter_first, scatter)


def _in_space_order(patch: np.ndarray, centroids_m: np.ndarray) -> np.ndarray:
    """The patches (M,) renumbered along a Morton curve through their centroids (each element's centroid
    (M x 3); a patch's, the mean of its elements'): the assembly adds each patch's block into the rows of
    its nodes, and the mesher's node numbers put one element's rows far apart (half the mesh, median), so
    patches taken in space order find those rows still in cache (the tangent's assembly 1.3x faster on the
    default mesh); the model stores its elements in that order, so that their own arrays are read in turn."""
    n_patches = int(patch.max()) + 1
    centre = np.stack([np.bincount(patch, centroids_m[:, c], n_patches) for c in range(3)], axis=1)
    centre /= np.bincount(patch, minlength=n_patches)[:, None]
    low, high = centre.min(axis=0), centre.max(axis=0)
    cells = np.minimum(((centre - low) / np.maximum(high - low, 1e-30) * 1024).astype(np.int64), 1023)
    code = np.zeros(n_patches, np.int64)
    for bit in range(10):  # interleave the bits of the x, y, z cells
        for axis in range(3):
            code |= ((cells[:, axis] >> bit) & 1) << (3 * bit + axis)
    rank = np.empty(n_patches, np.int64)
    rank[np.argsort(code, kind="stable")] = np.arange(n_patches)
    return rank[patch]


def model_for(mechanics, scene) -> NeoHookean:
    """The scene's neo-Hookean model on the mechanics' mesh, built once per process and mechanics."""
    if "neo_hookean" not in mechanics._runtime:
        mechanics._runtime["neo_hookean"] = model_with_moduli(mechanics, *element_moduli(mechanics, scene))
    return mechanics._runtime["neo_hookean"]


def element_moduli(mechanics, scene) -> tuple[np.ndarray, np.ndarray]:
    """Each element's Young's modulus (Pa) and Poisson ratio, from its material."""
    labels = mechanics.mesh.labels
    return (np.array([m.youngs_modulus_pa for m in scene.materials])[labels],
            np.array([m.poisson_ratio for m in scene.materials])[labels])


def model_with_moduli(mechanics, young_pa: np.ndarray, poisson: np.ndarray) -> NeoHookean:
    """A neo-Hookean model on the mechanics' mesh and volume patches with the given per-element moduli."""
    return neo_hookean(mechanics.points_m, mechanics.element_points, mechanics.point_dofs, mechanics.order,
                       young_pa, poisson, mechanics.element_patch if mechanics.order == 1 else None)


@numba.njit(cache=True)
def _patch_dofs(element_dofs, patch_first):
    # Each patch's DOFs in order of first appearance, and where each element's DOFs sit among them.
    n_elements, n_local = element_dofs.shape
    n_patches = len(patch_first) - 1
    dof_first = np.zeros(n_patches + 1, dtype=np.int64)
    dofs = np.empty(n_elements * n_local, dtype=np.int64)
    local = np.empty((n_elements, n_local), dtype=np.int64)
    for p in range(n_patches):
        start, count = dof_first[p], 0
        for e in range(patch_first[p], patch_first[p + 1]):
            for a in range(n_local):
                d = element_dofs[e, a]
                position = -1
                for k in range(count):
                    if dofs[start + k] == d:
                        position = k
                        break
                if position < 0:
                    position = count
                    dofs[start + count] = d
                    count += 1
                local[e, a] = position
        dof_first[p + 1] = start + count
    return dof_first, dofs[:dof_first[-1]].copy(), local


@numba.njit(cache=True)
def _pattern_rows(dof_first, dofs, n_dofs):
    # Row r's columns: every DOF of every patch holding r, once each (a marker per column), sorted.
    n_patches = len(dof_first) - 1
    holding_count = np.zeros(n_dofs + 1, dtype=np.int64)
    for d in dofs:
        holding_count[d + 1] += 1
    holding_first = np.cumsum(holding_count)
    holding = np.empty(len(dofs), dtype=np.int64)
    filled = holding_first[:-1].copy()
    for p in range(n_patches):
        for slot in range(dof_first[p], dof_first[p + 1]):
            holding[filled[dofs[slot]]] = p
            filled[dofs[slot]] += 1
    marker = np.full(n_dofs, -1, dtype=np.int64)
    indptr = np.zeros(n_dofs + 1, dtype=np.int64)
    capacity = 0
    for p in range(n_patches):
        size = dof_first[p + 1] - dof_first[p]
        capacity += size * size
    columns = np.empty(capacity, dtype=np.int32)
    for r in range(n_dofs):
        start = indptr[r]
        count = 0
        for slot in range(holding_first[r], holding_first[r + 1]):
            p = holding[slot]
            for k in range(dof_first[p], dof_first[p + 1]):
                c = dofs[k]
                if marker[c] != r:
                    marker[c] = r
                    columns[start + count] = c
                    count += 1
        columns[start:start + count] = np.sort(columns[start:start + count])
        indptr[r + 1] = start + count
    return indptr, columns[:indptr[-1]].copy()


@numba.njit(cache=True)
def _pattern_scatter(dof_first, dofs, indptr, indices):
    n_patches = len(dof_first) - 1
    scatter_first = np.zeros(n_patches + 1, dtype=np.int64)
    for p in range(n_patches):
        size = dof_first[p + 1] - dof_first[p]
        scatter_first[p + 1] = scatter_first[p] + size * size
    scatter = np.empty(scatter_first[-1], dtype=np.int32)
    for p in range(n_patches):
        lo, size = dof_first[p], dof_first[p + 1] - dof_first[p]
        for a in range(size):
            r = dofs[lo + a]
            row = indices[indptr[r]:indptr[r + 1]]
            for b in range(size):
                scatter[scatter_first[p] + a * size + b] = indptr[r] + np.searchsorted(row, dofs[lo + b])
    return scatter_first, scatter


# The patches are assembled in this many contiguous parts at once, each into its own force and matrix
# values, summed in part order: a fixed count, so the sums are the same on any machine and thread count.
ASSEMBLY_PARTS = 2


def _assemble(u, model: NeoHookean, force, data, tangent):
    n_patches = len(model.patch_first) - 1
    bounds = np.linspace(0, n_patches, ASSEMBLY_PARTS + 1).astype(np.int64)
    return _assemble_parts(u, bounds, force, data, tangent, model.kernel_arguments())


@numba.njit(cache=True, parallel=True)
def _assemble_parts(u, bounds, force, data, tangent, arrays):
    # The first part adds straight into the (zeroed) outputs, the others into their own, added after in
    # part order: the sums of one buffer per part, without two of the tangent's size to zero and add.
    later_force = np.zeros((ASSEMBLY_PARTS - 1, len(force)))
    later_data = np.zeros((ASSEMBLY_PARTS - 1, len(data)))
    part_energy = np.zeros(ASSEMBLY_PARTS)
    part_min_j = np.full(ASSEMBLY_PARTS, np.inf)
    for part in numba.prange(ASSEMBLY_PARTS):
        if part == 0:
            part_energy[part], part_min_j[part] = _assemble_range(
                bounds[part], bounds[part + 1], u, force, data, tangent, arrays)
        else:
            part_energy[part], part_min_j[part] = _assemble_range(
                bounds[part], bounds[part + 1], u, later_force[part - 1], later_data[part - 1], tangent, arrays)
    for part in range(ASSEMBLY_PARTS - 1):
        force += later_force[part]
        data += later_data[part]
    return np.sum(part_energy), np.min(part_min_j)


@numba.njit(cache=True)
def _assemble_range(first, last, u, force, data, tangent, arrays):
    (element_dofs, gradients, weights, mu, lam, patch_first, patch_dof_first, patch_dofs,
     local_dofs, patch_volume, scatter_first, scatter) = arrays
    n_quadrature, n_local = gradients.shape[1], gradients.shape[2]
    largest, most_elements = 0, 0
    for p in range(first, last):
        largest = max(largest, patch_dof_first[p + 1] - patch_dof_first[p])
        most_elements = max(most_elements, patch_first[p + 1] - patch_first[p])
    block_force = np.empty(largest)
    block = np.empty((largest, largest))
    volume_gradient = np.empty(largest)  # s = sum_q w J h: d (deformed volume) / d u
    deformation = np.empty((most_elements, n_quadrature, 3, 3))  # F and det F at each of the patch's points
    point_det = np.empty((most_elements, n_quadrature))
    energy, min_j = 0.0, np.inf
    finv = np.empty((3, 3))
    h = np.empty((n_local, 3))
    for p in range(first, last):
        size = patch_dof_first[p + 1] - patch_dof_first[p]
        e_first, e_last = patch_first[p], patch_first[p + 1]
        # A patch of one P1 element: its volume ratio is its det F, and the lambda term the point's own
        # (the same energy, force and tangent, without the patch's volume terms).
        on_volume = patch_volume and e_last - e_first > 1
        # First F and det F at every point, so that the patch's volume ratio, on which its lambda term's
        # force and tangent coefficients depend, is known before the points' terms are added.
        reference_volume, deformed_volume, inverted = 0.0, 0.0, False
        for e in range(e_first, e_last):
            for q in range(n_quadrature):
                g = gradients[e, q]
                f = deformation[e - e_first, q]
                for i in range(3):
                    for jj in range(3):
                        s = 1.0 if i == jj else 0.0
                        for a in range(n_local):
                            s += u[element_dofs[e, 3 * a + i]] * g[a, jj]
                        f[i, jj] = s
                det = (f[0, 0] * (f[1, 1] * f[2, 2] - f[1, 2] * f[2, 1])
                       - f[0, 1] * (f[1, 0] * f[2, 2] - f[1, 2] * f[2, 0])
                       + f[0, 2] * (f[1, 0] * f[2, 1] - f[1, 1] * f[2, 0]))
                point_det[e - e_first, q] = det
                min_j = min(min_j, det)
                inverted = inverted or not det > 0.0
                reference_volume += weights[e, q]
                deformed_volume += weights[e, q] * det
        if inverted:
            energy = np.inf
            continue
        # W_P = V lambda/2 (ln J_P)^2 with J_P = deformed / reference volume, d(deformed volume)/du = s: its
        # force is coefficient s, its tangent outer s s^T plus coefficient d s / d u, the last added point by point.
        coefficient, outer = 0.0, 0.0
        if on_volume:
            l_p = lam[e_first]
            ratio = deformed_volume / reference_volume
            log_ratio = np.log(ratio)
            energy += reference_volume * 0.5 * l_p * log_ratio * log_ratio
            coefficient = l_p * log_ratio / ratio
            outer = l_p * (1.0 - log_ratio) / (ratio * ratio * reference_volume)
        block_force[:size] = 0.0
        volume_gradient[:size] = 0.0
        if tangent:
            block[:size, :size] = 0.0
        for e in range(e_first, e_last):
            local = local_dofs[e]
            m_e, l_e = mu[e], lam[e]
            for q in range(n_quadrature):
                g = gradients[e, q]
                f = deformation[e - e_first, q]
                det = point_det[e - e_first, q]
                finv[0, 0] = (f[1, 1] * f[2, 2] - f[1, 2] * f[2, 1]) / det
                finv[0, 1] = (f[0, 2] * f[2, 1] - f[0, 1] * f[2, 2]) / det
                finv[0, 2] = (f[0, 1] * f[1, 2] - f[0, 2] * f[1, 1]) / det
                finv[1, 0] = (f[1, 2] * f[2, 0] - f[1, 0] * f[2, 2]) / det
                finv[1, 1] = (f[0, 0] * f[2, 2] - f[0, 2] * f[2, 0]) / det
                finv[1, 2] = (f[0, 2] * f[1, 0] - f[0, 0] * f[1, 2]) / det
                finv[2, 0] = (f[1, 0] * f[2, 1] - f[1, 1] * f[2, 0]) / det
                finv[2, 1] = (f[0, 1] * f[2, 0] - f[0, 0] * f[2, 1]) / det
                finv[2, 2] = (f[0, 0] * f[1, 1] - f[0, 1] * f[1, 0]) / det
                log_j = np.log(det)
                w = weights[e, q]
                trace_c = 0.0
                for i in range(3):
                    for jj in range(3):
                        trace_c += f[i, jj] * f[i, jj]
                energy += w * (0.5 * m_e * (trace_c - 3.0) - m_e * log_j)
                # Where the lambda term is the quadrature point's own, it is added here with the mu terms
                # (coefficient l_e); where it is the patch's, the point adds to the patch's volume terms.
                l_point = 0.0 if on_volume else l_e
                energy += w * 0.5 * l_point * log_j * log_j
                # h_a = F^-T grad N_a: the spatial gradient of N_a; it carries every F^-T term of P and the tangent.
                for a in range(n_local):
                    for i in range(3):
                        h[a, i] = finv[0, i] * g[a, 0] + finv[1, i] * g[a, 1] + finv[2, i] * g[a, 2]
                for a in range(n_local):
                    for i in range(3):
                        fg = f[i, 0] * g[a, 0] + f[i, 1] * g[a, 1] + f[i, 2] * g[a, 2]
                        block_force[local[3 * a + i]] += w * (m_e * fg + (l_point * log_j - m_e) * h[a, i])
                if on_volume:
                    for a in range(n_local):
                        for i in range(3):
                            volume_gradient[local[3 * a + i]] += w * det * h[a, i]
                if not tangent:
                    continue
                # The point's tangent: w (c_geo h_bi h_ak + l_point h_ai h_bk + mu g_a.g_b delta_ik), plus the
                # patch's coefficient times d s / d u = w J (h_ai h_bk - h_ak h_bi). Symmetric in (a i) <-> (b k):
                # each pair of nodes is computed once and added to both blocks.
                volume_part = coefficient * w * det
                c_swap = w * (m_e - l_point * log_j) - volume_part
                c_same = w * l_point + volume_part
                c_mu = w * m_e
                for a in range(n_local):
                    for b in range(a, n_local):
                        gg = c_mu * (g[a, 0] * g[b, 0] + g[a, 1] * g[b, 1] + g[a, 2] * g[b, 2])
                        for i in range(3):
                            ra = local[3 * a + i]
                            for k in range(3):
                                rb = local[3 * b + k]
                                value = c_swap * h[b, i] * h[a, k] + c_same * h[a, i] * h[b, k]
                                if i == k:
                                    value += gg
                                block[ra, rb] += value
                                if b != a:
                                    block[rb, ra] += value
        if on_volume:
            for a in range(size):
                block_force[a] += coefficient * volume_gradient[a]
            if tangent:
                for a in range(size):
                    for b in range(size):
                        block[a, b] += outer * volume_gradient[a] * volume_gradient[b]
        lo = patch_dof_first[p]
        for a in range(size):
            force[patch_dofs[lo + a]] += block_force[a]
        if tangent:
            at = scatter_first[p]
            for a in range(size):
                for b in range(size):
                    data[scatter[at + a * size + b]] += block[a, b]
    return energy, min_j
