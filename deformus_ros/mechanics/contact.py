"""Stage C: frictional contact of the rigid probe with the tissue, solved on the condensed tile it touches.

Per frame, with the compliance C of the tile of top surface the probe can reach (`condensation.py`), the
unknowns are the normal contact forces of the nodes touching the probe (and, for friction, the holding
forces of the nodes that stick). An active set is iterated until no node penetrates the probe and no contact
node pulls:

- Normal contact on the true surface: a contact node is held on the tangent plane of the probe at the
  probe's surface point closest to the node's current, deformed position (u . nu = (c - x) . nu, nu the
  outward normal at the closest point c), re-projected at every iteration until the nodes lie on the probe.
  The probe is convex, so a node on a tangent plane is outside it. (A plane frozen where the undeformed node
  projects along the beam would push a tilted probe's tissue sideways.) The first active set is the nodes
  the undeformed surface has inside the probe, projected along the beam.
- Adhesion friction (Adams): tangential traction tau = tau0 + alpha p on every contact node, along the
  probe's tangential motion. "Tangential" is in the tangent plane of the undeformed skin at the first-contact
  point: the probe's motion from the reference pose, minus its component along the skin's normal there (z on
  a flat top). A node whose tangential
  displacement along that direction would exceed the probe's sticks to it (u . d = probe's slide) and holds
  with whatever force that takes, up to tau; asking for more lets it slip again. The perpendicular
  tangential direction is frictionless. An untilted probe moves only along z, so it has no friction work.

Every result carries its status -- converged, the deepest penetration of any top-surface node (inside the
tile or not, from the recovered field), finite, smallest det F -- and `require_sound` turns a failed check
into a ContactError that says what failed and by how much. Frames depend only on the pose: the tile and the
starting active set are functions of the pose alone.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..backprojection import BackProjection, lower_surface, probe_surface_projection
from ..pose import Pose
from ..scene import Friction, Probe
from .assembly import Mechanics
from .condensation import TILE_MARGIN_M, ContactTile, contact_tile
from .fields import deformation_gradient_det

# A contact node counts as on the probe's surface within this (0.1 um: a thousandth of a pixel); deeper is
# penetration, refused in every frame.
PENETRATION_TOLERANCE_M = 1e-7
# Per stage. Re-projecting onto the curved fillet converges linearly, about four iterations per decade of the
# tolerance; the hard-case tests take 20-40.
MAX_ACTIVE_SET_ITERATIONS = 100
# Beyond this fraction of the phantom's depth a small-strain model is meaningless: refused with an error.
MAX_INDENTATION_FRACTION = 0.25
# Top-surface nodes up to this far below the probe's lower surface (along the beam) may be drawn into
# contact as the tissue deforms: the tile must cover them.
CANDIDATE_GAP_M = 2e-3
# A tile too small for the contact (nodes outside it penetrate) is replaced by one covering them too.
MAX_TILE_ATTEMPTS = 3


class ContactError(RuntimeError):
    """A frame whose contact solution fails a check: it must be refused, never used."""


@dataclass(frozen=True, eq=False)
class ContactResult:
    in_contact: bool
    indentation_m: float
    contact_force_n: np.ndarray  # (3,) total force of the probe on the tissue, phantom frame
    normal_force_n: float  # contact_force_n along the beam (positive: pushing into the tissue)
    contact_area_m2: float
    max_penetration_m: float  # deepest top-surface node inside the probe, anywhere on the surface
    min_contact_pressure_pa: float  # >= 0: no contact node pulls
    iterations: int
    converged: bool
    min_det_f: float  # smallest det F of any element (> 0: nothing inverted)
    stages: tuple[str, ...]
    stage_seconds: dict
    tile: ContactTile | None  # the condensed surface the solve ran on (None: no node near the probe)
    nodal_forces_n: np.ndarray  # (B, 3) on the tile's points
    contact_pressure_pa: np.ndarray  # (B,)
    active: np.ndarray  # (B,) bool: touching the probe
    stick: np.ndarray  # (B,) bool: held at the probe's tangential motion
    contact_normals: np.ndarray  # (B, 3) the probe's outward normal each contact node is held along
    surface_displacement_m: np.ndarray  # (B, 3) of the tile's points
    surface_points_m: np.ndarray  # (B, 3) reference positions of the tile's points
    point_displacement_m: np.ndarray | None  # (P, 3) at every finite-element point; None: nothing moved

    def torque_about(self, point_m: np.ndarray) -> np.ndarray:
        """Torque (3,) about `point_m` of the forces the probe exerts on the tissue, applied where the
        tissue touches it (deformed positions), phantom frame."""
        arm = self.surface_points_m + self.surface_displacement_m - np.asarray(point_m, dtype=float)
        return np.cross(arm, self.nodal_forces_n).sum(axis=0)

    @property
    def problems(self) -> list[str]:
        """What is wrong with this solution, each with its numbers; empty when it can be used."""
        found = []
        if not self.converged:
            found.append(f"the contact active set did not converge in {self.iterations} iterations")
        if self.point_displacement_m is not None and not np.all(np.isfinite(self.point_displacement_m)):
            bad = int(np.count_nonzero(~np.isfinite(self.point_displacement_m).all(axis=1)))
            found.append(f"the displacement field is not finite at {bad} nodes")
        if not self.max_penetration_m <= PENETRATION_TOLERANCE_M:
            found.append(f"the tissue penetrates the probe by {self.max_penetration_m * 1e3:.3g} mm "
                         f"(tolerance {PENETRATION_TOLERANCE_M * 1e3:g} mm)")
        if not self.min_contact_pressure_pa >= 0.0:
            found.append(f"a contact node pulls on the probe ({self.min_contact_pressure_pa:.3g} Pa)")
        if not self.min_det_f > 0.0:
            found.append(f"the deformation inverts elements (min det F = {self.min_det_f:.3g}) at indentation "
                         f"{self.indentation_m * 1e3:.2f} mm: beyond the small-strain model")
        return found

    def require_sound(self) -> None:
        problems = self.problems
        if problems:
            raise ContactError("; ".join(problems))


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
        return probe_surface_projection(self.probe, self.pose, points_m)[0]

    def closest(self, points_m: np.ndarray):
        """Signed distance and the outward normal at the closest point of the probe's surface."""
        return probe_surface_projection(self.probe, self.pose, points_m)


def solve_contact(mechanics: Mechanics, probe: Probe, pose: Pose, back_projection: BackProjection,
                  friction: Friction | None) -> ContactResult:
    """Contact (and friction, unless `friction` is None or frictionless) for one pose. A probe that does not
    reach the tissue returns a zero result without any FEM work. Raises ContactError for a pose too deep for
    the model; other failed checks are in the result (`problems`, `require_sound`)."""
    if not back_projection.in_contact:
        return _no_contact(in_contact=False)
    depth_limit = MAX_INDENTATION_FRACTION * _phantom_depth(mechanics)
    if back_projection.indentation_m > min(depth_limit, probe.body_height_m):
        raise ContactError(f"indentation {back_projection.indentation_m * 1e3:.2f} mm exceeds the limit "
                           f"{min(depth_limit, probe.body_height_m) * 1e3:.2f} mm "
                           f"({MAX_INDENTATION_FRACTION:g} x phantom depth, at most the probe body height) "
                           "of the small-strain contact model")
    translation = back_projection.rigid_displacement(back_projection.contact_point_m[None])[0]
    return solve_indenter(mechanics, ProbeIndenter(probe, pose), translation,
                          back_projection.indentation_m, friction, back_projection.surface_normal)


def _phantom_depth(mechanics: Mechanics) -> float:
    return float(-mechanics.points_m[:, 2].min())


def _no_contact(in_contact: bool, indentation_m: float = 0.0, stage_seconds: dict | None = None) -> ContactResult:
    none3, none1 = np.zeros((0, 3)), np.zeros(0)
    return ContactResult(in_contact, indentation_m, np.zeros(3), 0.0, 0.0, 0.0, 0.0, 0, True, 1.0, (),
                         stage_seconds or {}, None, none3, none1, none1.astype(bool), none1.astype(bool),
                         none3, none3, none3, None)


@dataclass
class _ActiveSet:
    """The iteration state over the tile's points."""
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
                   friction: Friction | None, surface_normal=(0.0, 0.0, 1.0)) -> ContactResult:
    """The contact solve for any convex rigid indenter moving by `translation_m` from first contact, on the
    tile that covers the top-surface nodes it can reach.

    `indenter` needs `beam` (unit direction into the tissue), `project(points)`, `signed_distance(points)` and
    `closest(points)`
    as `ProbeIndenter` has them (a validation test passes a flat punch). `surface_normal`: the undeformed
    skin's unit normal at first contact (friction acts in its tangent plane).
    """
    timings: dict[str, float] = {}
    top = mechanics.top_points_m
    overlap, _ = indenter.project(top)
    reachable = overlap > -CANDIDATE_GAP_M
    if not reachable.any():  # touching between nodes: nothing of the mesh is in reach
        return _no_contact(True, float(indentation_m))
    lower, upper = top[reachable, :2].min(axis=0), top[reachable, :2].max(axis=0)
    for _ in range(MAX_TILE_ATTEMPTS):
        start = time.perf_counter()
        tile, prepared = contact_tile(mechanics, lower, upper)
        if prepared:
            timings["contact_prepare"] = timings.get("contact_prepare", 0.0) + time.perf_counter() - start
        result, top_gap = _solve_on_tile(mechanics, tile, indenter, translation_m, indentation_m, friction,
                                         timings, surface_normal)
        penetrating = tile.outside & (top_gap < -PENETRATION_TOLERANCE_M)
        if not penetrating.any():
            return result
        # The tile was too small for this contact: cover the nodes that went through too.
        lower = np.minimum(lower, top[penetrating, :2].min(axis=0) - TILE_MARGIN_M)
        upper = np.maximum(upper, top[penetrating, :2].max(axis=0) + TILE_MARGIN_M)
    return result  # still penetrating: its max_penetration_m says so, and require_sound refuses it


def _solve_on_tile(mechanics: Mechanics, tile: ContactTile, indenter, translation_m, indentation_m,
                   friction, timings, surface_normal=(0.0, 0.0, 1.0)) -> tuple[ContactResult, np.ndarray]:
    """The solve on one tile, and the signed distance of every deformed top-surface point to the probe."""
    start = time.perf_counter()
    x = tile.points_m
    overlap, normal = indenter.project(x)
    state = _ActiveSet(required=np.where(overlap > 0, overlap, 0.0) * (normal @ indenter.beam),
                       normal=normal, active=overlap > 0, stick=np.zeros(len(x), bool),
                       grazing=np.zeros(len(x), bool), released=np.zeros(len(x), bool),
                       normal_force=np.zeros(len(x)), hold_force=np.zeros(len(x)),
                       forces=np.zeros((len(x), 3)), displacement=np.zeros((len(x), 3)))
    iterations, converged = _iterate(tile, indenter, state, None)
    state.released[:] = False
    stages = ["contact"]
    timings["contact"] = time.perf_counter() - start

    surface_normal = np.asarray(surface_normal, dtype=float)
    tangential = translation_m - (translation_m @ surface_normal) * surface_normal
    slide = float(np.linalg.norm(tangential))
    if (friction is not None and not friction.frictionless and converged
            and slide > 1e-9 * max(indentation_m, 1e-12)):
        start = time.perf_counter()
        more, converged = _iterate(tile, indenter, state, (friction, tangential / slide, slide))
        iterations += more
        stages.append("friction")
        timings["friction"] = time.perf_counter() - start

    start = time.perf_counter()
    field = mechanics.displacement_from_forces(tile.points, state.forces)
    top = mechanics.top_points_m + field[mechanics.top_points]
    gap = indenter.signed_distance(top)
    min_det_f = float(deformation_gradient_det(mechanics, field).min()) if np.all(np.isfinite(field)) else np.nan
    timings["displacement_field"] = time.perf_counter() - start
    area = tile.nodal_area_m2
    # Pressure from the nodal reaction forces per unit (lumped) area; exact for P1 under a uniform pressure,
    # a nodal estimate for P2 (whose consistent vertex loads vanish).
    pressure = np.where(state.active, state.normal_force / area, 0.0)
    total = state.forces.sum(axis=0)
    return ContactResult(
        in_contact=True, indentation_m=float(indentation_m), contact_force_n=total,
        normal_force_n=float(total @ indenter.beam), contact_area_m2=float(area[state.active].sum()),
        max_penetration_m=float(max(0.0, -gap.min())) if np.all(np.isfinite(gap)) else np.inf,
        min_contact_pressure_pa=float(pressure[state.active].min()) if state.active.any() else 0.0,
        iterations=iterations, converged=converged, min_det_f=min_det_f, stages=tuple(stages),
        stage_seconds=timings, tile=tile, nodal_forces_n=state.forces, contact_pressure_pa=pressure,
        active=state.active.copy(), stick=state.stick.copy(), contact_normals=state.normal,
        surface_displacement_m=state.displacement,
        surface_points_m=x, point_displacement_m=field), gap


def _iterate(tile: ContactTile, indenter, s: _ActiveSet, friction_setup) -> tuple[int, bool]:
    """Semi-smooth active-set iterations on the condensed system until the sets stop changing and every
    contact node lies on the probe's surface (within PENETRATION_TOLERANCE_M of its closest point).

    With friction, a node on the rim of the contact can cycle: inactive, it is dragged into the probe; active,
    its adhesion tau0 (which does not vanish with the pressure) pulls it off. Such a node, penetrating again
    after it was released in this stage, is kept in contact without friction: at the rim p -> 0 and there is
    no adhesion to speak of."""
    x = tile.points_m
    n_points = len(x)
    compliance = tile.compliance.reshape(n_points, 3, n_points, 3)
    for iteration in range(1, MAX_ACTIVE_SET_ITERATIONS + 1):
        active = np.flatnonzero(s.active)
        s.normal_force[:] = 0.0
        s.hold_force[:] = 0.0
        s.forces[:] = 0.0
        if len(active):
            _solve_linear(compliance, tile.load_area_m2, s, active, friction_setup)
        dofs = (3 * active[:, None] + np.arange(3)).ravel()
        # C is symmetric: gathering its rows is contiguous, its columns are not.
        s.displacement = (s.forces[active].ravel() @ tile.compliance[dofs]).reshape(n_points, 3)

        changed = False
        force_scale = max(float(np.abs(s.normal_force).max()), 1e-300)
        pulling = s.active & (s.normal_force < -1e-10 * force_scale)
        if pulling.any():
            s.active &= ~pulling
            s.stick &= ~pulling
            s.released |= pulling
            changed = True
        deformed = x + s.displacement
        distance, normal = indenter.closest(deformed)
        penetrating = ~s.active & ~pulling & (distance < -PENETRATION_TOLERANCE_M)
        # Contact on the true surface: each contact node is held on the tangent plane at the probe's point
        # closest to where the node is now, re-projected every iteration until the nodes lie on the probe.
        off_surface = s.active & (np.abs(distance) > PENETRATION_TOLERANCE_M)
        holding = s.active | penetrating
        if off_surface.any() or penetrating.any():
            surface_point = deformed[holding] - distance[holding, None] * normal[holding]
            s.normal[holding] = normal[holding]
            s.required[holding] = np.einsum("ij,ij->i", surface_point - x[holding], normal[holding])
            s.active |= penetrating
            if friction_setup is not None:
                s.grazing |= penetrating & s.released
            changed = True
        if friction_setup is not None:
            friction, direction, slide = friction_setup
            along = s.displacement @ direction
            limit = friction.tau0_pa * tile.load_area_m2 + friction.alpha * s.normal_force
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


def element_det_f(mechanics: Mechanics, result: ContactResult) -> np.ndarray:
    """Smallest det F per element for a result (tests assert > 0 everywhere)."""
    if result.point_displacement_m is None:
        return np.ones(len(mechanics.element_points))
    return deformation_gradient_det(mechanics, result.point_displacement_m)
