"""Stage C: frictional contact of the rigid probe with the tissue, solved on the condensed top surface.

Per frame, with the compliance C of the reachable top-surface nodes (fem.py), the unknowns are the normal
contact forces of the nodes touching the probe (and, for friction, the holding forces of the nodes that
stick). An active set is iterated until no node penetrates the probe and no contact node pulls:

- Normal contact: a node under the probe face is projected along the beam onto the probe's lower surface;
  it must reach that surface's tangent plane (u . nu = delta (n . nu), delta the overlap along the beam,
  nu the probe's outward normal there). The probe is convex, so a node on the tangent plane is outside it.
- Adhesion friction (Adams): tangential traction tau = tau0 + alpha p on every contact node, along the
  probe's tangential motion. "Tangential" is in the plane of the undeformed top surface: the probe's motion
  from the reference pose, minus its component along the surface normal z. A node whose tangential
  displacement along that direction would exceed the probe's sticks to it (u . d = probe's slide) and holds
  with whatever force that takes, up to tau; asking for more lets it slip again. The perpendicular
  tangential direction is frictionless. An untilted probe moves only along z, so it has no friction work.

Frames depend only on the pose: the active set starts from the geometric overlap every time.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numba
import numpy as np

from .backprojection import BackProjection, lower_surface, probe_signed_distance
from .fem import Mechanics, deformation_gradient_det, element_gradients, shape_functions
from .pose import Pose
from .scene import Friction, Probe

PENETRATION_TOLERANCE_M = 1e-9
MAX_ACTIVE_SET_ITERATIONS = 50  # per stage; the hard-case tests converge in far fewer
# Beyond this fraction of the phantom's depth a small-strain model is meaningless: refused with an error.
MAX_INDENTATION_FRACTION = 0.25
BARYCENTRIC_TOLERANCE = 1e-9
MAX_GRID_CELLS = 2_000_000


class ContactError(RuntimeError):
    """A frame that the small-strain contact model cannot represent (too deep, elements would invert)."""


@dataclass(frozen=True, eq=False)
class ContactResult:
    in_contact: bool
    indentation_m: float
    contact_force_n: np.ndarray  # (3,) total force of the probe on the tissue, phantom frame
    normal_force_n: float  # contact_force_n along the beam (positive: pushing into the tissue)
    contact_area_m2: float
    max_penetration_m: float
    min_contact_pressure_pa: float  # >= 0: no contact node pulls
    iterations: int
    converged: bool
    within_reach: bool  # False: the probe also overlaps top-surface nodes outside the condensed reach
    stages: tuple[str, ...]
    stage_seconds: dict
    nodal_forces_n: np.ndarray  # (B, 3) on the condensed points
    contact_pressure_pa: np.ndarray  # (B,)
    active: np.ndarray  # (B,) bool: touching the probe
    stick: np.ndarray  # (B,) bool: held at the probe's tangential motion
    surface_displacement_m: np.ndarray  # (B, 3) of the condensed points
    surface_points_m: np.ndarray  # (B, 3) reference positions of the condensed points
    _cache: dict = field(default_factory=dict, repr=False)

    def torque_about(self, point_m: np.ndarray) -> np.ndarray:
        """Torque (3,) about `point_m` of the forces the probe exerts on the tissue, applied where the
        tissue touches it (deformed positions), phantom frame."""
        arm = self.surface_points_m + self.surface_displacement_m - np.asarray(point_m, dtype=float)
        return np.cross(arm, self.nodal_forces_n).sum(axis=0)


@dataclass(frozen=True)
class PointLocation:
    element: np.ndarray  # (N,) element index, -1 outside the mesh (void lumen, above the surface, outside)
    shape_values: np.ndarray  # (N, 4 or 10) shape-function values in that element


class ProbeIndenter:
    """The rounded-cuboid probe at a pose, as the contact solver sees a rigid indenter."""

    def __init__(self, probe: Probe, pose: Pose):
        self.probe, self.pose = probe, pose
        self.beam = pose.rotation[:, 2]

    def project(self, points_m: np.ndarray):
        """Overlap along the beam (m, > 0 inside the probe; -inf where the beam line misses the face) and
        the probe's outward unit normal at the lower-surface point above each point (N x 3, phantom frame)."""
        q = self.pose.to_probe(points_m)
        height, normal, _ = lower_surface(self.probe, q[:, 0], q[:, 1])
        return height - q[:, 2], normal @ self.pose.rotation.T

    def signed_distance(self, points_m: np.ndarray) -> np.ndarray:
        return probe_signed_distance(self.probe, self.pose, points_m)


def solve_contact(mechanics: Mechanics, probe: Probe, pose: Pose, back_projection: BackProjection,
                  friction: Friction | None) -> ContactResult:
    """Contact (and friction, unless `friction` is None or frictionless) for one pose. A probe that does not
    reach the tissue returns a zero result without any FEM work."""
    if not back_projection.in_contact:
        return _no_contact(mechanics)
    depth_limit = MAX_INDENTATION_FRACTION * _phantom_depth(mechanics)
    if back_projection.indentation_m > min(depth_limit, probe.body_height_m):
        raise ContactError(f"indentation {back_projection.indentation_m * 1e3:.2f} mm exceeds the limit "
                           f"{min(depth_limit, probe.body_height_m) * 1e3:.2f} mm "
                           f"({MAX_INDENTATION_FRACTION:g} x phantom depth, at most the probe body height) "
                           "of the small-strain contact model")
    translation = back_projection.rigid_displacement(back_projection.contact_point_m[None])[0]
    return solve_indenter(mechanics, ProbeIndenter(probe, pose), translation,
                          back_projection.indentation_m, friction)


def _phantom_depth(mechanics: Mechanics) -> float:
    return float(-mechanics.points_m[:, 2].min())


def _no_contact(mechanics: Mechanics) -> ContactResult:
    b = len(mechanics.condensed_points)
    zeros = np.zeros((b, 3))
    return ContactResult(False, 0.0, np.zeros(3), 0.0, 0.0, 0.0, 0.0, 0, True, True, (), {}, zeros,
                         np.zeros(b), np.zeros(b, bool), np.zeros(b, bool), zeros, mechanics.condensed_points_m)


@dataclass
class _ActiveSet:
    """The iteration state over the condensed points."""
    required: np.ndarray  # normal displacement each node must reach when active
    normal: np.ndarray  # constraint direction (probe's outward normal), (B, 3)
    active: np.ndarray
    stick: np.ndarray
    grazing: np.ndarray  # nodes carried without friction (see _iterate)
    released: np.ndarray  # nodes released for pulling during the current stage
    normal_force: np.ndarray  # lambda, (B,)
    hold_force: np.ndarray  # mu of sticking nodes, (B,)
    forces: np.ndarray  # (B, 3)
    displacement: np.ndarray  # (B, 3)


def solve_indenter(mechanics: Mechanics, indenter, translation_m: np.ndarray, indentation_m: float,
                   friction: Friction | None) -> ContactResult:
    """The active-set solve for any convex rigid indenter moving by `translation_m` from first contact.

    `indenter` needs `beam` (unit direction into the tissue), `project(points)` and `signed_distance(points)`
    as `ProbeIndenter` has them (a validation test passes a flat punch).
    """
    timings: dict[str, float] = {}
    start = time.perf_counter()
    x = mechanics.condensed_points_m
    overlap, normal = indenter.project(x)
    state = _ActiveSet(required=np.where(overlap > 0, overlap, 0.0) * (normal @ indenter.beam),
                       normal=normal, active=overlap > 0, stick=np.zeros(len(x), bool),
                       grazing=np.zeros(len(x), bool), released=np.zeros(len(x), bool),
                       normal_force=np.zeros(len(x)), hold_force=np.zeros(len(x)),
                       forces=np.zeros((len(x), 3)), displacement=np.zeros((len(x), 3)))
    iterations, converged = _iterate(mechanics, indenter, state, None)
    state.released[:] = False
    stages = ["contact"]
    timings["contact"] = time.perf_counter() - start

    tangential = np.array([translation_m[0], translation_m[1], 0.0])
    slide = float(np.linalg.norm(tangential))
    if (friction is not None and not friction.frictionless and converged
            and slide > 1e-9 * max(indentation_m, 1e-12)):
        start = time.perf_counter()
        more, converged = _iterate(mechanics, indenter, state, (friction, tangential / slide, slide))
        iterations += more
        stages.append("friction")
        timings["friction"] = time.perf_counter() - start

    gap = indenter.signed_distance(x + state.displacement)
    outside = mechanics.points_m[mechanics.uncondensed_top_points]
    within_reach = not np.any(indenter.signed_distance(outside) < -PENETRATION_TOLERANCE_M) if len(outside) \
        else True
    area = mechanics.nodal_area_m2
    # Pressure from the nodal reaction forces per unit (lumped) area, as DESIGN.md defines it; exact for P1
    # under a uniform pressure, a nodal estimate for P2 (whose consistent vertex loads vanish).
    pressure = np.where(state.active, state.normal_force / area, 0.0)
    total = state.forces.sum(axis=0)
    return ContactResult(
        in_contact=True, indentation_m=float(indentation_m), contact_force_n=total,
        normal_force_n=float(total @ indenter.beam), contact_area_m2=float(area[state.active].sum()),
        max_penetration_m=float(max(0.0, -gap.min())) if len(gap) else 0.0,
        min_contact_pressure_pa=float(pressure[state.active].min()) if state.active.any() else 0.0,
        iterations=iterations, converged=converged, within_reach=within_reach, stages=tuple(stages),
        stage_seconds=timings, nodal_forces_n=state.forces, contact_pressure_pa=pressure,
        active=state.active.copy(), stick=state.stick.copy(), surface_displacement_m=state.displacement,
        surface_points_m=x)


def _iterate(mechanics: Mechanics, indenter, s: _ActiveSet, friction_setup) -> tuple[int, bool]:
    """Semi-smooth active-set iterations on the condensed system until the sets stop changing.

    With friction, a node on the rim of the contact can cycle: inactive, it is dragged into the probe; active,
    its adhesion tau0 (which does not vanish with the pressure) pulls it off. Such a node, penetrating again
    after it was released in this stage, is kept in contact without friction: at the rim p -> 0 and there is
    no adhesion to speak of."""
    x = mechanics.condensed_points_m
    n_points = len(x)
    compliance = mechanics.compliance.reshape(n_points, 3, n_points, 3)
    for iteration in range(1, MAX_ACTIVE_SET_ITERATIONS + 1):
        active = np.flatnonzero(s.active)
        s.normal_force[:] = 0.0
        s.hold_force[:] = 0.0
        s.forces[:] = 0.0
        if len(active):
            _solve_linear(compliance, mechanics.load_area_m2, s, active, friction_setup)
        dofs = (3 * active[:, None] + np.arange(3)).ravel()
        # C is symmetric: gathering its rows is contiguous, its columns are not.
        s.displacement = (s.forces[active].ravel() @ mechanics.compliance[dofs]).reshape(n_points, 3)

        changed = False
        force_scale = max(float(np.abs(s.normal_force).max()), 1e-300)
        pulling = s.active & (s.normal_force < -1e-10 * force_scale)
        if pulling.any():
            s.active &= ~pulling
            s.stick &= ~pulling
            s.released |= pulling
            changed = True
        deformed = x + s.displacement
        penetrating = ~s.active & ~pulling & (indenter.signed_distance(deformed) < -PENETRATION_TOLERANCE_M)
        if penetrating.any():
            overlap, normal = indenter.project(deformed[penetrating])
            surface_point = deformed[penetrating] + np.maximum(overlap, 0.0)[:, None] * indenter.beam
            s.normal[penetrating] = normal
            s.required[penetrating] = np.einsum("ij,ij->i", surface_point - x[penetrating], normal)
            s.active |= penetrating
            if friction_setup is not None:
                s.grazing |= penetrating & s.released
            changed = True
        if friction_setup is not None:
            friction, direction, slide = friction_setup
            along = s.displacement @ direction
            limit = friction.tau0_pa * mechanics.load_area_m2 + friction.alpha * s.normal_force
            overshoot = s.active & ~s.stick & ~s.grazing & ~pulling & (along > slide * (1 + 1e-9))
            slipping = s.stick & ~pulling & (s.hold_force > limit * (1 + 1e-9))
            if overshoot.any() or slipping.any():
                s.stick = (s.stick | overshoot) & ~slipping
                changed = True
        if not changed:
            return iteration, True
    return MAX_ACTIVE_SET_ITERATIONS, False


def _solve_linear(compliance4: np.ndarray, area: np.ndarray, s: _ActiveSet, active: np.ndarray,
                  friction_setup) -> None:
    """One linear solve for a fixed active/stick set: normal forces lambda (and holding forces mu)."""
    normal = s.normal[active]
    if friction_setup is None:
        block = compliance4[active][:, :, active]  # (A, 3, A, 3)
        matrix = np.einsum("ia,iajb,jb->ij", normal, block, normal)
        lam = np.linalg.solve(matrix, s.required[active])
        s.normal_force[active] = lam
        s.forces[active] = lam[:, None] * normal
        return
    friction, direction, slide = friction_setup
    stuck = active[s.stick[active]]
    slipping = ~s.stick[active] & ~s.grazing[active]
    nodes = np.concatenate([active, stuck])
    # Constraint rows: the normal of each active node, the slide direction of each sticking node.
    rows = np.vstack([normal, np.broadcast_to(direction, (len(stuck), 3))])
    # Unknowns: lambda (force along nu, plus alpha lambda along d while slipping) and mu (along d).
    columns = np.vstack([normal + friction.alpha * slipping[:, None] * direction,
                         np.broadcast_to(direction, (len(stuck), 3))])
    block = compliance4[nodes][:, :, nodes]
    matrix = np.einsum("ia,iajb,jb->ij", rows, block, columns)
    adhesion = np.zeros((len(nodes), 3))
    adhesion[:len(active)] = (friction.tau0_pa * area[active] * slipping)[:, None] * direction
    rhs = np.concatenate([s.required[active], np.full(len(stuck), slide)])
    rhs -= np.einsum("ia,iajb,jb->i", rows, block, adhesion)
    solution = np.linalg.solve(matrix, rhs)
    lam, mu = solution[:len(active)], solution[len(active):]
    s.normal_force[active] = lam
    s.hold_force[stuck] = mu
    forces = lam[:, None] * columns[:len(active)] + adhesion[:len(active)]
    s.forces[active] = forces
    s.forces[stuck] += mu[:, None] * direction


# --------------------------------------------------------------------------------------------- fields
def displacement_field(mechanics: Mechanics, result: ContactResult) -> np.ndarray:
    """Displacement of every finite-element point (P x 3), recovered once per result with one solve of the
    factorised stiffness. Raises ContactError when an element would invert (det F <= 0)."""
    if "field" not in result._cache:
        if not result.in_contact:
            result._cache["field"] = np.zeros_like(mechanics.points_m)
            return result._cache["field"]
        u = mechanics.displacement_from_condensed_forces(result.nodal_forces_n)
        worst = float(deformation_gradient_det(mechanics, u).min())
        if not worst > 0.0:
            raise ContactError(f"the deformation inverts elements (min det F = {worst:.3g}) at indentation "
                               f"{result.indentation_m * 1e3:.2f} mm: beyond the small-strain model")
        result._cache["field"] = u
    return result._cache["field"]


def locate_points(mechanics: Mechanics, points_m: np.ndarray) -> PointLocation:
    """Element and shape-function values of reference points (N x 3). Points in no element get element -1.

    The search is a uniform bucket grid over the mesh (each element listed in every cell its bounding box
    touches), then barycentric coordinates of the candidates in the point's cell: complete, and about ten
    times faster here than a k-d tree query over element centroids (70 ms for 1e5 points at k = 1 on two
    cores, before any barycentric test). Keep the result to reuse it for the same points in later frames.
    """
    points = np.ascontiguousarray(points_m, dtype=float).reshape(-1, 3)
    prepare_point_location(mechanics)
    origin, cell, shape, starts, members = mechanics._runtime["grid"]
    first_vertex, inverse_jacobian = element_gradients(mechanics)
    element, bary = _locate_in_grid(points, origin, cell, shape, starts, members, first_vertex,
                                    inverse_jacobian)
    return PointLocation(element, shape_functions(mechanics.order, bary))


def prepare_point_location(mechanics: Mechanics) -> None:
    """Build the bucket grid `locate_points` searches (once per process and mechanics)."""
    if "grid" not in mechanics._runtime:
        mechanics._runtime["grid"] = _build_grid(mechanics)


def _build_grid(mechanics: Mechanics):
    vertices = mechanics.points_m[mechanics.element_points[:, :4]]
    lower, upper = vertices.min(axis=1), vertices.max(axis=1)
    # Cells the size of the smallest elements' typical extent, so few candidates where points are wanted;
    # larger on a huge domain, so the grid stays below MAX_GRID_CELLS.
    extent = mechanics.points_m.max(axis=0) - mechanics.points_m.min(axis=0)
    cell = max(float(np.percentile(np.max(upper - lower, axis=1), 10)),
               float(np.prod(extent) / MAX_GRID_CELLS) ** (1 / 3))
    origin = mechanics.points_m.min(axis=0) - cell
    shape = np.ceil((mechanics.points_m.max(axis=0) + cell - origin) / cell).astype(np.int64) + 1
    pad = 1e-9 * cell
    first = np.floor((lower - pad - origin) / cell).astype(np.int64)
    last = np.floor((upper + pad - origin) / cell).astype(np.int64)
    centroids = vertices.mean(axis=1)
    starts, members = _fill_grid(first, last, shape, centroids, origin, cell)
    return origin, cell, shape, starts, members


@numba.njit(cache=True)
def _fill_grid(first, last, shape, centroids, origin, cell):
    """CSR lists of the elements touching each cell, nearest centroid first: the element that holds a
    point is then usually among the first few tried."""
    n_cells = shape[0] * shape[1] * shape[2]
    counts = np.zeros(n_cells + 1, dtype=np.int64)
    for e in range(first.shape[0]):
        for i in range(first[e, 0], last[e, 0] + 1):
            for j in range(first[e, 1], last[e, 1] + 1):
                for k in range(first[e, 2], last[e, 2] + 1):
                    counts[(i * shape[1] + j) * shape[2] + k + 1] += 1
    starts = np.cumsum(counts)
    fill = starts[:-1].copy()
    members = np.empty(starts[-1], dtype=np.int64)
    for e in range(first.shape[0]):
        for i in range(first[e, 0], last[e, 0] + 1):
            for j in range(first[e, 1], last[e, 1] + 1):
                for k in range(first[e, 2], last[e, 2] + 1):
                    c = (i * shape[1] + j) * shape[2] + k
                    members[fill[c]] = e
                    fill[c] += 1
    for i in range(shape[0]):
        for j in range(shape[1]):
            for k in range(shape[2]):
                c = (i * shape[1] + j) * shape[2] + k
                lo, hi = starts[c], starts[c + 1]
                if hi - lo < 2:
                    continue
                centre = origin + (np.array([i, j, k]) + 0.5) * cell
                distance = np.empty(hi - lo)
                for m in range(lo, hi):
                    d = centroids[members[m]] - centre
                    distance[m - lo] = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
                members[lo:hi] = members[lo:hi][np.argsort(distance, kind="mergesort")]
    return starts, members


@numba.njit(cache=True, parallel=True)
def _locate_in_grid(points, origin, cell, shape, starts, members, first_vertex, inverse_jacobian):
    """First element of the point's cell that contains it, else the least-outside one within tolerance."""
    n = points.shape[0]
    element = np.full(n, -1, dtype=np.int64)
    bary = np.zeros((n, 4))
    for p in numba.prange(n):
        i = int(np.floor((points[p, 0] - origin[0]) / cell))
        j = int(np.floor((points[p, 1] - origin[1]) / cell))
        k = int(np.floor((points[p, 2] - origin[2]) / cell))
        if i < 0 or j < 0 or k < 0 or i >= shape[0] or j >= shape[1] or k >= shape[2]:
            continue
        c = (i * shape[1] + j) * shape[2] + k
        best, best_element = -np.inf, -1
        b0 = b1 = b2 = b3 = 0.0
        for m in range(starts[c], starts[c + 1]):
            e = members[m]
            d0 = points[p, 0] - first_vertex[e, 0]
            d1 = points[p, 1] - first_vertex[e, 1]
            d2 = points[p, 2] - first_vertex[e, 2]
            l1 = inverse_jacobian[e, 0, 0] * d0 + inverse_jacobian[e, 0, 1] * d1 + inverse_jacobian[e, 0, 2] * d2
            l2 = inverse_jacobian[e, 1, 0] * d0 + inverse_jacobian[e, 1, 1] * d1 + inverse_jacobian[e, 1, 2] * d2
            l3 = inverse_jacobian[e, 2, 0] * d0 + inverse_jacobian[e, 2, 1] * d1 + inverse_jacobian[e, 2, 2] * d2
            l0 = 1.0 - l1 - l2 - l3
            worst = min(min(l0, l1), min(l2, l3))
            if worst > best:
                best, best_element = worst, e
                b0, b1, b2, b3 = l0, l1, l2, l3
                if worst >= 0.0:
                    break
        if best >= -BARYCENTRIC_TOLERANCE:
            element[p] = best_element
            bary[p, 0], bary[p, 1], bary[p, 2], bary[p, 3] = b0, b1, b2, b3
    return element, bary


def displacement_at(mechanics: Mechanics, result: ContactResult, points_m: np.ndarray,
                    location: PointLocation | None = None) -> np.ndarray:
    """Displacement (N x 3) at reference points (phantom frame). Rows of points that lie in no element --
    the void lumen, above the undeformed surface, outside the phantom -- are NaN: the caller drops them.
    Pass a `locate_points` result to skip the search for points located before."""
    location = location if location is not None else locate_points(mechanics, points_m)
    u = displacement_field(mechanics, result)
    inside = location.element >= 0
    out = np.full((len(location.element), 3), np.nan)
    nodes = mechanics.element_points[location.element[inside]]
    out[inside] = np.einsum("nk,nkc->nc", location.shape_values[inside], u[nodes])
    return out


def _displacements_in_box(mechanics: Mechanics, result: ContactResult, pose: Pose, lower_probe_m,
                          upper_probe_m) -> np.ndarray:
    """Displacements (probe frame) of the finite-element points whose reference position, in the probe
    frame at `pose`, lies in the box [lower, upper]."""
    if not result.in_contact:
        return np.zeros((0, 3))
    q = pose.to_probe(mechanics.points_m)
    inside = np.all((q >= np.asarray(lower_probe_m)) & (q <= np.asarray(upper_probe_m)), axis=1)
    return displacement_field(mechanics, result)[inside] @ pose.rotation


def displacement_bounds_in_box(mechanics: Mechanics, result: ContactResult, pose: Pose, lower_probe_m,
                               upper_probe_m) -> tuple[float, np.ndarray]:
    """Largest |u|, and largest |u . axis| for each probe axis (lateral, elevation, beam), of the
    finite-element points whose reference position, in the probe frame at `pose`, lies in the box
    [lower, upper]. The per-axis bounds say how far the field of view must grow along each axis to catch
    every scatterer that moves into it."""
    u = _displacements_in_box(mechanics, result, pose, lower_probe_m, upper_probe_m)
    if not len(u):
        return 0.0, np.zeros(3)
    return float(np.linalg.norm(u, axis=1).max()), np.abs(u).max(axis=0)


def max_displacement_in_box(mechanics: Mechanics, result: ContactResult, pose: Pose,
                            lower_probe_m, upper_probe_m) -> float:
    """Largest |u| of finite-element points whose reference position, in the probe frame at `pose`, lies in
    the box [lower, upper]."""
    return displacement_bounds_in_box(mechanics, result, pose, lower_probe_m, upper_probe_m)[0]


def element_det_f(mechanics: Mechanics, result: ContactResult) -> np.ndarray:
    """Smallest det F per element for a result (tests assert > 0 everywhere)."""
    if not result.in_contact:
        return np.ones(len(mechanics.element_points))
    u = mechanics.displacement_from_condensed_forces(result.nodal_forces_n)
    return deformation_gradient_det(mechanics, u)
