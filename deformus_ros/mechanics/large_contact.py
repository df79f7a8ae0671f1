"""Stage C, large strain: frictionless contact of the rigid probe with neo-Hookean tissue (`hyperelastic.py`).

Newton's method on the whole mesh with a semi-smooth active set on the true surface: at every iteration each
top-surface node of the contact tile is projected to the probe's closest point from where it is now; an
active node is held on the tangent plane there (its normal displacement prescribed, its tangential motion
free: no friction), a node that penetrates joins, a node whose contact force pulls leaves. The probe moves
from where the last solution was (the previous frame of a sequence, or first contact) in steps of at most
LOAD_STEP_M, each solved to equilibrium, so the deepest frame starts from a nearby equilibrium.

Each Newton step solves the tangent system restricted to the active constraints with MINRES (it may be
indefinite far from equilibrium), preconditioned by the exact constrained solve of the *linear* stiffness
(its factorisation and the tile's condensed compliance, both precomputed for the linear model): K_T changes
every iteration but is never factorised (the default mesh's factorisation takes seconds). The tangent includes
the probe's curvature at each contact node. A step is shortened until no element inverts (J > 0 at every
quadrature point) and a merit of residual and constraint violation falls.

A solution is returned only when it is converged: the residual below RESIDUAL_TOLERANCE of the contact
force, every active node on the probe within PENETRATION_TOLERANCE_M, no node inside it, no node pulling,
and the load balance (contact force against the support's reaction) closed to LOAD_BALANCE_TOLERANCE.
Anything else -- too deep, an element that would invert, no convergence -- is a ContactError that says
what and where, never a NaN.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse.linalg as spla
from scipy.spatial.transform import Rotation, Slerp

from ..backprojection import BackProjection
from ..pose import Pose
from ..scene import Probe, Scene
from .assembly import Mechanics
from .condensation import TILE_MARGIN_M, contact_tile
from .contact import (MAX_TILE_ATTEMPTS, PENETRATION_TOLERANCE_M, ContactError, ContactResult,
                      ProbeIndenter, reachable_region)
from .fields import deformation_gradient_det
from .hyperelastic import NeoHookean, model_for

# The probe moves at most this far between two equilibria (first contact -> pose, or frame -> frame).
LOAD_STEP_M = 1e-3
MAX_NEWTON_ITERATIONS = 40  # per load step
RESIDUAL_TOLERANCE = 1e-7  # |projected residual| / |contact force|
LOAD_BALANCE_TOLERANCE = 1e-6  # |contact force + support reaction| / |contact force|
# Intermediate load steps only need to be a good start for the next one.
INTERMEDIATE_RESIDUAL_TOLERANCE, INTERMEDIATE_PENETRATION_M = 1e-4, 1e-5
# Each tangent solve is as accurate as the Newton iterate is close (Eisenstat-Walker): loose far from the
# solution, tight near it, so Newton keeps its rate without paying for precision it throws away.
KRYLOV_TOLERANCE_RANGE = (1e-6, 1e-2)
MAX_KRYLOV_ITERATIONS = 200
MIN_STEP_FRACTION = 2.0 ** -10
# Deeper than this fraction of the phantom's depth the probe's fillet would press a third of the block
# flat: refused rather than attempted.
MAX_INDENTATION_FRACTION = 0.4
STAGE = "contact_neo_hookean"


@dataclass(frozen=True, eq=False)
class Equilibrium:
    """A solved frame's state, the start of the next frame of a sequence."""
    pose: Pose
    displacement: np.ndarray  # (n_dofs,) over all DOFs


def solve_large_contact(mechanics: Mechanics, scene: Scene, pose: Pose, back_projection: BackProjection,
                        start: Equilibrium | None = None) -> tuple[ContactResult, Equilibrium]:
    """The neo-Hookean frictionless contact at `pose`, moving the probe from `start` (the previous frame's
    equilibrium; None or a pose further away than the indentation: from first contact, undeformed)."""
    if not back_projection.in_contact:
        raise ValueError("solve_large_contact: the probe does not touch the tissue (no contact to solve)")
    depth = float(-mechanics.points_m[:, 2].min())
    limit = min(MAX_INDENTATION_FRACTION * depth, scene.probe.body_height_m)
    if back_projection.indentation_m > limit:
        raise ContactError(f"indentation {back_projection.indentation_m * 1e3:.2f} mm exceeds the limit "
                           f"{limit * 1e3:.2f} mm ({MAX_INDENTATION_FRACTION:g} x phantom depth, at most the "
                           "probe body height) of the neo-Hookean contact model")
    timings: dict[str, float] = {}
    model = model_for(mechanics, scene)
    if start is None or (np.linalg.norm(start.pose.position_m - pose.position_m)
                         > back_projection.indentation_m):
        start = Equilibrium(back_projection.reference_pose, np.zeros(model.n_dofs))
    indenter = ProbeIndenter(scene.probe, pose)
    top = mechanics.top_points_m
    region = reachable_region(mechanics, indenter)
    if region is None:
        raise ContactError("neo-Hookean contact: no top-surface node lies under the probe")
    lower, upper = region
    for _ in range(MAX_TILE_ATTEMPTS):
        clock = time.perf_counter()
        tile, prepared = contact_tile(mechanics, lower, upper)
        if prepared:
            timings["contact_prepare"] = timings.get("contact_prepare", 0.0) + time.perf_counter() - clock
        clock = time.perf_counter()
        solver = _TileSolver(mechanics, model, tile)
        u, iterations = start.displacement.copy(), 0
        for step_pose, last in _pose_path(start.pose, pose, scene.probe):
            u, used = solver.equilibrium(ProbeIndenter(scene.probe, step_pose), u, final=last)
            iterations += used
        timings[STAGE] = timings.get(STAGE, 0.0) + time.perf_counter() - clock
        field = u[mechanics.point_dofs]
        gap, _ = indenter.closest(top + field[mechanics.top_points])
        penetrating = tile.outside & (gap < -PENETRATION_TOLERANCE_M)
        if not penetrating.any():
            result = solver.result(indenter, u, back_projection.indentation_m, iterations, gap, timings)
            return result, Equilibrium(pose, u)
        lower = np.minimum(lower, top[penetrating, :2].min(axis=0) - TILE_MARGIN_M)
        upper = np.maximum(upper, top[penetrating, :2].max(axis=0) + TILE_MARGIN_M)
    raise ContactError(f"neo-Hookean contact: the skin outside the largest contact tile penetrates the probe by "
                       f"{-gap.min() * 1e3:.3g} mm")


def _curvature_stiffness(indenter: ProbeIndenter, points_m: np.ndarray, force_n: np.ndarray) -> np.ndarray:
    """force x the Hessian of the signed distance to the probe at each point (N x 3 x 3, phantom frame).

    The probe is its core box (the body shrunk by the fillet radius r) grown by r, so outside the core the
    distance is |x - core| - r: zero Hessian over a flat face, (I - n n^T - a a^T) / rho along a fillet edge
    of axis a, (I - n n^T) / rho at a corner, rho = distance to the core."""
    probe, pose = indenter.probe, indenter.pose
    q = pose.to_probe(points_m)
    half = np.array([probe.face_length_m / 2, probe.face_width_m / 2, probe.body_height_m / 2])
    r = probe.fillet_radius_m
    centred = q - np.array([0.0, 0.0, -half[2]])
    d = np.abs(centred) - (half - r)
    beyond = np.maximum(d, 0.0)
    rho = np.linalg.norm(beyond, axis=1)
    curved = (d > 0).sum(axis=1) >= 2
    n = np.where(centred < 0, -1.0, 1.0) * beyond / np.maximum(rho, 1e-300)[:, None]
    # I - n n^T, less the edge's axis (the direction along which the point is within the core's extent)
    hessian = np.eye(3) - n[:, :, None] * n[:, None, :] - (d <= 0)[:, :, None] * np.eye(3)[None]
    hessian = np.where(curved[:, None, None], hessian / np.maximum(rho, 1e-300)[:, None, None], 0.0)
    rotation = pose.rotation
    return force_n[:, None, None] * np.einsum("ia,nab,jb->nij", rotation, hessian, rotation)


def _pose_path(start: Pose, end: Pose, probe: Probe):
    """Poses from `start` (excluded) to `end` (included), no two further apart than LOAD_STEP_M at any point
    of the probe face; each with whether it is the last."""
    rotations = Rotation.from_matrix(np.stack([start.rotation, end.rotation]))
    angle = float((rotations[1] * rotations[0].inv()).magnitude())
    reach = np.linalg.norm(end.position_m - start.position_m) + angle * probe.face_length_m / 2
    steps = max(1, int(np.ceil(reach / LOAD_STEP_M)))
    slerp = Slerp([0.0, 1.0], rotations)
    for k in range(1, steps + 1):
        t = k / steps
        if k == steps:
            yield end, True
        else:
            rotation = slerp([t]).as_matrix()[0]
            yield Pose(start.position_m + t * (end.position_m - start.position_m), rotation), False


class _TileSolver:
    """Newton iterations for one mechanics, neo-Hookean model and contact tile."""

    def __init__(self, mechanics: Mechanics, model: NeoHookean, tile):
        self.mechanics, self.model, self.tile = mechanics, model, tile
        self.free = np.zeros(model.n_dofs, dtype=bool)
        self.free[mechanics.free_dofs] = True
        self.tile_dofs = mechanics.point_dofs[tile.points]  # (B, 3)
        self.factor = mechanics.single_precision_factor()
        n = len(tile.points)
        self.compliance4 = tile.compliance.reshape(n, 3, n, 3)
        # Converts a constraint violation (m) into a force for the line search's merit.
        self.stiffness_scale_n_m = float(mechanics.stiffness.diagonal()[self.tile_dofs].mean())

    # ---------------------------------------------------------------------------------- one load step
    def equilibrium(self, indenter: ProbeIndenter, u: np.ndarray, final: bool) -> tuple[np.ndarray, int]:
        residual_tolerance = RESIDUAL_TOLERANCE if final else INTERMEDIATE_RESIDUAL_TOLERANCE
        penetration_tolerance = PENETRATION_TOLERANCE_M if final else INTERMEDIATE_PENETRATION_M
        x_ref = self.tile.points_m
        # Nodes on the probe count too: a warm start's contact.
        active, required, normal = self._first_constraints(indenter, u, -penetration_tolerance)
        distance = -required  # the violation the first step removes, as the merit sees it
        multiplier = np.zeros(len(active))
        force, tangent, _, _ = self.model.evaluate(u)
        for iteration in range(1, MAX_NEWTON_ITERATIONS + 1):
            if iteration > 1:
                residual = self._project(np.where(self.free, force, 0.0), active, normal)
                scale = max(float(np.linalg.norm(multiplier[active])), 1e-300)
                pulling = active & (multiplier < 0)
                off_surface = active & (np.abs(distance) > penetration_tolerance)
                penetrating = ~active & (distance < -penetration_tolerance)
                if (not (pulling.any() or off_surface.any() or penetrating.any())
                        and np.linalg.norm(residual) <= residual_tolerance * scale):
                    return u, iteration - 1
                active = (active & ~pulling) | penetrating
                required = -distance
            if not active.any():
                # Nothing holds the tissue, which carries no other load: it springs back to its stress-free
                # state, where the probe may still overlap some nodes (a probe only touching the skin, or
                # lifted from a deeper frame: then it does not).
                u = np.zeros_like(u)
                active, required, normal = self._first_constraints(indenter, u, penetration_tolerance)
                if not active.any():
                    return u, iteration - 1
                distance, multiplier = -required, np.zeros(len(active))
                force, tangent, _, _ = self.model.evaluate(u)
            dofs = self.tile_dofs[active]
            constrained = np.zeros(self.model.n_dofs)
            constrained[dofs] = required[active, None] * normal[active]
            curvature = _curvature_stiffness(indenter, x_ref[active] + u[dofs], np.maximum(multiplier[active], 0.0))
            rhs = -self._project(np.where(self.free, force + tangent @ constrained, 0.0), active, normal)
            tolerance = KRYLOV_TOLERANCE_RANGE[1] if iteration == 1 else float(
                np.clip(np.linalg.norm(residual) / scale, *KRYLOV_TOLERANCE_RANGE))
            tangential = self._krylov(tangent, curvature, rhs, active, normal, tolerance)
            if tangential is None:  # far from equilibrium the curvature term can make the tangent indefinite
                curvature = np.zeros_like(curvature)
                tangential = self._krylov(tangent, curvature, rhs, active, normal, tolerance)
            if tangential is None:
                raise ContactError(f"neo-Hookean contact: the tangent solve did not converge in "
                                   f"{MAX_KRYLOV_ITERATIONS} MINRES iterations")
            step = constrained + tangential
            merit = self._merit(force, distance, normal, active)
            u, force, tangent, distance, normal = self._line_search(indenter, u, step, active, merit)
            # An active node's contact force is the normal part of its internal force: the constraint takes
            # up whatever the tissue pushes back with there. It decides which nodes pull.
            multiplier = np.where(active, np.einsum("ij,ij->i", force[self.tile_dofs], normal), 0.0)
        raise ContactError(f"neo-Hookean contact did not converge in {MAX_NEWTON_ITERATIONS} Newton iterations "
                           f"(residual {np.linalg.norm(residual) / scale:.2g} of the contact force)")

    def _first_constraints(self, indenter, u, min_overlap_m):
        """The first active set as the linear model's: a node that overlaps the probe by more than
        `min_overlap_m` along the beam moves along the normal of the probe's lower surface above it by that
        overlap (a closest point from deep inside the fillet would send it sideways).
        Returns (active, required normal displacement, normal)."""
        overlap, normal = indenter.project(self.tile.points_m + u[self.tile_dofs])
        active = overlap > min_overlap_m
        return active, np.where(active, overlap, 0.0) * (normal @ indenter.beam), normal

    def _merit(self, force, distance, normal, active) -> float:
        """How far a state is from the solution for the current active set: the projected residual and the
        constraint violation (active nodes off the probe, others inside it) as forces, squared."""
        residual = self._project(np.where(self.free, force, 0.0), active, normal)
        violation = np.concatenate([distance[active], np.minimum(distance[~active], 0.0)])
        return float(residual @ residual + (self.stiffness_scale_n_m * np.linalg.norm(violation)) ** 2)

    def _line_search(self, indenter, u, step, active, merit):
        """The longest step in 1, 1/2, 1/4, ... that inverts no element and lowers the merit (the full step
        is kept if nothing shorter lowers it: the active set may have changed under it)."""
        fraction, fallback = 1.0, None
        while fraction >= MIN_STEP_FRACTION:
            trial = u + fraction * step
            trial_force, tangent, energy, min_j = self.model.evaluate(trial)
            if min_j > 0 and np.isfinite(energy):
                distance, normal = indenter.closest(self.tile.points_m + trial[self.tile_dofs])
                state = trial, trial_force, tangent, distance, normal
                if self._merit(trial_force, distance, normal, active) < (1 - 1e-4 * fraction) * merit:
                    return state
                fallback = fallback or state
            fraction /= 2
        if fallback is not None:
            return fallback
        raise ContactError(f"neo-Hookean contact: any step of the Newton update down to "
                           f"{MIN_STEP_FRACTION:.2g} of it would invert an element (min J "
                           f"{min_j:.3g}): the deformation is beyond the model's reach")

    # ---------------------------------------------------------------------------------- linear algebra
    def _project(self, vector: np.ndarray, active: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """Remove the components along the probe normal at the active nodes (the constrained directions)."""
        out = vector.copy()
        dofs = self.tile_dofs[active]
        n = normal[active]
        out[dofs] -= np.einsum("ij,ij->i", out[dofs], n)[:, None] * n
        return out

    def _krylov(self, tangent, curvature, rhs, active, normal, tolerance) -> np.ndarray | None:
        """Solve P (K_T - lambda H) P v = rhs for v in the constrained space with MINRES,
        preconditioned by the exact constrained solve of the linear stiffness. `curvature` (A x 3 x 3) is
        lambda H of each active node: its contact force times the Hessian of its distance to the probe, the
        term that lets a node slide around the rounded fillet at Newton's rate. None: no convergence."""
        free = self.free
        n_active = normal[active]
        dofs = self.tile_dofs[active]
        index = np.flatnonzero(active)
        # N^T C_AA N: the linear compliance of the active nodes along their normals.
        coupling = np.einsum("ia,iajb,jb->ij", n_active, self.compliance4[index][:, :, index], n_active)
        coupling_factor = scipy.linalg.cho_factor(coupling)
        size = self.model.n_dofs

        def back_solve(vector):
            out = np.zeros(size)
            out[free] = self.factor.solve(vector[free])
            return out

        def precondition(vector):
            y = back_solve(self._project(vector, active, normal))
            multiplier = scipy.linalg.cho_solve(coupling_factor, np.einsum("ij,ij->i", y[dofs], n_active))
            load = np.zeros(size)
            load[dofs] = multiplier[:, None] * n_active
            return self._project(y - back_solve(load), active, normal)

        def operator(vector):
            v = self._project(np.where(free, vector, 0.0), active, normal)
            out = tangent @ v
            out[dofs] -= np.einsum("iab,ib->ia", curvature, v[dofs])
            return self._project(np.where(free, out, 0.0), active, normal)

        a = spla.LinearOperator((size, size), matvec=operator, dtype=float)
        m = spla.LinearOperator((size, size), matvec=precondition, dtype=float)
        solution, info = spla.minres(a, rhs, rtol=tolerance, maxiter=MAX_KRYLOV_ITERATIONS, M=m)
        if info != 0 or not np.all(np.isfinite(solution)):
            return None
        return self._project(np.where(free, solution, 0.0), active, normal)

    # ---------------------------------------------------------------------------------- the result
    def result(self, indenter, u, indentation_m, iterations, top_gap, timings) -> ContactResult:
        mechanics, tile = self.mechanics, self.tile
        force, _, _, _ = self.model.evaluate(u, tangent=False)
        x = tile.points_m + u[self.tile_dofs]
        distance, normal = indenter.closest(x)
        nodal = force[self.tile_dofs]
        normal_force = np.einsum("ij,ij->i", nodal, normal)
        active = np.abs(distance) <= PENETRATION_TOLERANCE_M
        active &= normal_force > 0
        forces = np.where(active[:, None], normal_force[:, None] * normal, 0.0)
        total = forces.sum(axis=0)
        support = np.zeros(self.model.n_dofs)
        support[mechanics.fixed_dofs] = force[mechanics.fixed_dofs]
        reaction = support[mechanics.point_dofs].sum(axis=0)
        imbalance = float(np.linalg.norm(total + reaction) / max(np.linalg.norm(total), 1e-300))
        if not imbalance <= LOAD_BALANCE_TOLERANCE:
            raise ContactError(f"neo-Hookean contact: the load balance is off by {imbalance:.2g} of the contact "
                               f"force (tolerance {LOAD_BALANCE_TOLERANCE:g})")
        field = u[mechanics.point_dofs]
        area = tile.nodal_area_m2
        pressure = np.where(active, normal_force / area, 0.0)
        min_det_f = float(deformation_gradient_det(mechanics, field).min())
        return ContactResult(
            in_contact=True, indentation_m=float(indentation_m), contact_force_n=total,
            normal_force_n=float(total @ indenter.beam), contact_area_m2=float(area[active].sum()),
            max_penetration_m=float(max(0.0, -top_gap.min())), min_contact_pressure_pa=
            float(pressure[active].min()) if active.any() else 0.0, iterations=iterations, converged=True,
            min_det_f=min_det_f, stages=tuple(timings), stage_seconds=dict(timings), tile=tile,
            nodal_forces_n=forces, contact_pressure_pa=pressure, active=active,
            stick=np.zeros(len(active), dtype=bool), contact_normals=normal, surface_displacement_m=x - tile.points_m,
            surface_points_m=tile.points_m, point_displacement_m=field)
