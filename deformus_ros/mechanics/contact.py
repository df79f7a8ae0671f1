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
- Adhesion friction (Adams), a 2-D stick-slip law with memory (`friction.py`): once the normal contact has
  converged, every contact node starts stuck to its anchor on the probe (in a frame that continues a
  sequence, the contact nodes are those the last frame's skin puts in the probe), held at the probe point
  closest to its anchor by a force of three unknown components; return mapping lets a node whose
  tangential holding force exceeds tau0 A + alpha lambda slip with exactly that force, along the direction
  that pulls it towards its anchor, until the stick and slip sets and the slip directions settle. It runs
  whenever the scene has friction and the probe touches, straight-down indentation included: the skin under
  the face is held from spreading.

Every result carries its status -- converged, the deepest penetration of any top-surface node (inside the
tile or not, from the recovered field), finite, its strain and smallest det F averaged over 3 mm cubes
(independent of the mesh), and its inverted elements -- and `require_sound` turns a failed check into a
ContactError that says what failed and by how much. The linear model is refused where the averaged det F
folds the tissue over (<= 0), not where a single element inverts: under the probe's rounded corner the
pointwise strain of the linear solution grows without bound as the mesh is refined, so elements invert from
about 3 mm on a fine mesh and not at all on a coarse one (`inverted_elements` reports them). A neo-Hookean
solution must invert no element. Frames depend only on the pose and the history:
the tile and the starting active set are functions of the pose alone.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numba
import numpy as np
from scipy.linalg.lapack import dpotrf as _potrf, dpotrs as _potrs

from ..backprojection import BackProjection, lower_surface, probe_surface_projection
from ..pose import Pose
from ..scene import Friction, Probe
from .assembly import FieldRecoveryError, Mechanics
from .condensation import TILE_MARGIN_M, ContactTile, compliance_among, contact_tile, restricted_tile
from .fields import deformation_gradient_det, deformation_under_contact
from .friction import ContactHistory, history_after, history_for
from .skin_points import facet_penetration_m

# A contact node counts as on the probe's surface within this (0.1 um: a thousandth of a pixel); deeper is
# penetration, refused in every frame.
PENETRATION_TOLERANCE_M = 1e-7
# Per stage. Re-projecting onto the curved fillet converges linearly, about four iterations per decade of the
# tolerance; the hard-case tests take 20-40.
MAX_ACTIVE_SET_ITERATIONS = 100
# The friction stage's slip directions converge linearly too, slowly where the whole contact slips (a
# sideways slide: a factor of about 0.8 an iteration, 150-250 iterations, 0.2-0.4 s; stick-slip frames take
# 15-40).
MAX_FRICTION_ITERATIONS = 300
# Beyond this fraction of the phantom's depth a small-strain model is meaningless: refused with an error.
MAX_INDENTATION_FRACTION = 0.25
# Top-surface nodes up to this far below the probe's lower surface (along the beam) may be drawn into
# contact as the tissue deforms: the tile must cover them.
CANDIDATE_GAP_M = 2e-3
# A slipping node's friction direction has settled when it turns by less than this (radians) in an
# iteration: the friction force is then right to 1e-4 of itself, far below the mesh's error of a few per cent.
SLIP_DIRECTION_TOLERANCE = 1e-4
# Contact nodes are released for pulling only while no stick-slip state changes and every slip direction
# turns by less than this in an iteration: before that, the known slip forces of one iteration are those of
# the last, and the negative pressures they cause are transients, not the state (releasing them let a whole
# slide's contact come off, its drag collapse, and the released nodes come back without friction).
SLIP_SETTLING_TOLERANCE = 1e-2
# ... for at most this many iterations in a stage (a pull that comes and goes can itself keep
# the slip from settling). Past them, pulling nodes are released one at a time (_iterate); 5 keeps every
# frame of the freehand sweep's drag whole at the fewest iterations (measured: 0, 5, 10, 20 deferrals).
MAX_DEFERRED_RELEASES = 5
# A slipping node's direction moves this share of the way to its trial direction in an iteration, halved
# (down to the least) each time the move reverses and grown back by half while it does not (_return_mapping).
INITIAL_SLIP_RELAXATION = 0.5
MIN_SLIP_RELAXATION = 1 / 64
# A node that sticks again after slipping more often than this in one friction stage is cycling between the
# two states: it is carried without friction (see _return_mapping).
MAX_STICK_SLIP_SWITCHES = 3
# A solve that left out points which then penetrate is repeated on the whole tile, and a tile too small for
# the contact (nodes outside it penetrate) is replaced by one covering them too: this many solves at most.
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
    history: ContactHistory | None = None  # where the contact nodes stick, for the next frame
    # Contact nodes the friction stage carried without friction, because they cycled between states
    # (see _iterate and _return_mapping): their share says how far the frame's drag can be trusted.
    frictionless_nodes: int = 0
    # Deepest skin facet centroid inside the probe beyond its chord allowance (skin_points.py): the linear
    # contact holds the nodes, so its facets can cut into the probe's fillet; reported with every frame.
    # NaN: not measured (solve_indenter with an indenter other than the probe).
    max_facet_penetration_m: float = float("nan")
    # grad u averaged over 3 mm cubes under the contact (fields.deformation_under_contact): its largest
    # principal strain and its smallest det(I + grad u) (<= 0: the linear solution folds the tissue over)
    strain: float = 0.0
    averaged_min_det_f: float = 1.0
    inverted_elements: int = 0  # elements with det F <= 0

    @property
    def large_strain(self) -> bool:
        """Solved by the neo-Hookean model (large_contact.py), not the linear one."""
        return "contact_neo_hookean" in self.stages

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
        if self.large_strain and not self.min_det_f > 0.0:
            found.append(f"the deformation inverts {self.inverted_elements} elements (min det F = "
                         f"{self.min_det_f:.3g}) at indentation {self.indentation_m * 1e3:.2f} mm")
        if not self.large_strain and self.averaged_min_det_f <= 0.0:  # (NaN: a field not finite, above)
            found.append(f"the deformation folds the tissue over (det F averaged over 3 mm cubes "
                         f"{self.averaged_min_det_f:.3g}, strain {self.strain:.3g}) at indentation "
                         f"{self.indentation_m * 1e3:.2f} mm: beyond the small-strain model "
                         "(mechanics.model: neo_hookean solves large strain)")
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
                  friction: Friction | None, history: ContactHistory | None = None) -> ContactResult:
    """Contact (and friction, unless `friction` is None or frictionless) for one pose, continuing from the
    previous frame's `history` (forgotten after a jump, `friction.history_for`). A probe that does not reach
    the tissue returns a zero result without any FEM work. Raises ContactError for a pose too deep for the
    model; other failed checks are in the result (`problems`, `require_sound`)."""
    if not back_projection.in_contact:
        return _no_contact(in_contact=False)
    depth_limit = MAX_INDENTATION_FRACTION * _phantom_depth(mechanics)
    if back_projection.indentation_m > min(depth_limit, probe.body_height_m):
        raise ContactError(f"indentation {back_projection.indentation_m * 1e3:.2f} mm exceeds the limit "
                           f"{min(depth_limit, probe.body_height_m) * 1e3:.2f} mm "
                           f"({MAX_INDENTATION_FRACTION:g} x phantom depth, at most the probe body height) "
                           "of the small-strain contact model")
    if friction is not None:
        history = history_for(probe, history, pose, friction.history_reset_m)
    indenter = ProbeIndenter(probe, pose)
    result = solve_indenter(mechanics, indenter, back_projection.rigid_displacement, back_projection.indentation_m,
                            friction, history)
    if result.tile is None:
        return dataclasses.replace(result, max_facet_penetration_m=0.0)
    start = time.perf_counter()  # a check of the recovered field, timed with it
    facets = facet_penetration_m(mechanics, result.tile, result.surface_displacement_m, indenter,
                                 probe.fillet_radius_m)
    result.stage_seconds["displacement_field"] = (result.stage_seconds.get("displacement_field", 0.0)
                                                  + time.perf_counter() - start)
    return dataclasses.replace(result, max_facet_penetration_m=facets)


def _phantom_depth(mechanics: Mechanics) -> float:
    return float(-mechanics.points_m[:, 2].min())


def _no_contact(in_contact: bool, indentation_m: float = 0.0, stage_seconds: dict | None = None) -> ContactResult:
    none3, none1 = np.zeros((0, 3)), np.zeros(0)
    return ContactResult(in_contact, indentation_m, np.zeros(3), 0.0, 0.0, 0.0, 0.0, 0, True, 1.0, (),
                         stage_seconds or {}, None, none3, none1, none1.astype(bool), none1.astype(bool),
                         none3, none3, none3, None, max_facet_penetration_m=0.0)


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
    forces: np.ndarray  # (B, 3)
    displacement: np.ndarray  # (B, 3)
    targets: np.ndarray | None = None  # (B, 3) where each node sticks (friction only), phantom frame
    slip_direction: np.ndarray | None = None  # (B, 3) unit, in the tangent plane: friction force on a slipping node
    slip_force: np.ndarray | None = None  # (B,) magnitude of that force, tau0 A + alpha lambda of the last iteration
    switches: np.ndarray | None = None  # (B,) how often each node went from slip back to stick in this stage
    # (B,) how far a slipping node's direction moves towards its trial direction in an iteration, and (B, 3)
    # its last such move (see _return_mapping)
    relaxation: np.ndarray | None = None
    last_turn: np.ndarray | None = None


def reachable_region(mechanics: Mechanics, indenter) -> tuple[np.ndarray, np.ndarray] | None:
    """The x-y box of the top-surface nodes within CANDIDATE_GAP_M (along the beam) of the indenter: what
    a contact tile must cover. None when no node is in reach."""
    top = mechanics.top_points_m
    reachable = indenter.project(top)[0] > -CANDIDATE_GAP_M
    if not reachable.any():
        return None
    return top[reachable, :2].min(axis=0), top[reachable, :2].max(axis=0)


def solve_indenter(mechanics: Mechanics, indenter, rigid_displacement, indentation_m: float,
                   friction: Friction | None, history: ContactHistory | None = None) -> ContactResult:
    """The contact solve for any convex rigid indenter moved by `rigid_displacement` (points -> displacement,
    the rigid motion from first contact), on the tile that covers the top-surface nodes it can reach.
    `history`: the anchors of the previous frame (`friction.py`), None for a frame without one.

    `indenter` needs `beam` (unit direction into the tissue), `project(points)`, `signed_distance(points)` and
    `closest(points)` as `ProbeIndenter` has them (a validation test passes a flat punch), and `pose` for a
    history.
    """
    timings: dict[str, float] = {}
    top = mechanics.top_points_m
    region = reachable_region(mechanics, indenter)
    if region is None:  # touching between nodes: nothing of the mesh is in reach
        return _no_contact(True, float(indentation_m))
    lower, upper = region
    whole_tile = False
    for _ in range(MAX_TILE_ATTEMPTS):
        start = time.perf_counter()
        tile, prepared = contact_tile(mechanics, lower, upper)
        if prepared:
            timings["contact_prepare"] = timings.get("contact_prepare", 0.0) + time.perf_counter() - start
        result, top_gap, unsolved = _solve_on_tile(mechanics, tile, indenter, rigid_displacement, indentation_m,
                                                   friction, history, timings, whole_tile)
        penetrating = unsolved & (top_gap < -PENETRATION_TOLERANCE_M)
        if not penetrating.any():
            return result
        # Nodes left out of the solve went through: solve on every point of the tile, and where the tile
        # itself was too small for this contact, on one that covers those nodes too.
        whole_tile = True
        beyond = penetrating & tile.outside
        if beyond.any():
            lower = np.minimum(lower, top[beyond, :2].min(axis=0) - TILE_MARGIN_M)
            upper = np.maximum(upper, top[beyond, :2].max(axis=0) + TILE_MARGIN_M)
    return result  # still penetrating: its max_penetration_m says so, and require_sound refuses it


def _near_probe(indenter, tile: ContactTile, history: ContactHistory | None) -> np.ndarray:
    """(B,) the tile points the active-set iterations follow: those within CANDIDATE_GAP_M of the probe,
    along the beam or in any direction, undeformed or where the last frame of a sequence left them, and the
    last frame's contact nodes. The tile is sized for every pose in its area; a frame's contact can reach
    a third of it, and the iterations' cost goes with the number of points they follow. Whether any other
    point went through the probe is checked on the recovered field (`solve_indenter`)."""
    x = tile.points_m
    near = (indenter.project(x)[0] > -CANDIDATE_GAP_M) | (indenter.signed_distance(x) < CANDIDATE_GAP_M)
    if history is not None:
        near |= indenter.signed_distance(x + history.displacement_for(tile.points)) < CANDIDATE_GAP_M
        near |= history.anchors_for(tile.points)[0]
    return near


def _solve_on_tile(mechanics: Mechanics, tile: ContactTile, indenter, rigid_displacement, indentation_m,
                   friction, history, timings, whole_tile: bool) -> tuple[ContactResult, np.ndarray, np.ndarray]:
    """The solve on one tile (on the points near the probe, or on all of them), the signed distance of every
    deformed top-surface point to the probe, and which top-surface points the solve left out."""
    start = time.perf_counter()
    near = np.ones(len(tile.points), bool) if whole_tile else _near_probe(indenter, tile, history)
    followed = restricted_tile(tile, near)
    x = followed.points_m
    overlap, normal = indenter.project(x)
    state = _ActiveSet(required=np.where(overlap > 0, overlap, 0.0) * (normal @ indenter.beam),
                       normal=normal, active=overlap > 0, stick=np.zeros(len(x), bool),
                       grazing=np.zeros(len(x), bool), released=np.zeros(len(x), bool),
                       normal_force=np.zeros(len(x)), forces=np.zeros((len(x), 3)),
                       displacement=np.zeros((len(x), 3)))
    with_friction = friction is not None and not friction.frictionless
    # A frame that continues a sequence starts its friction stage from the contact the last frame left
    # (_contact_from_history), which replaces the frictionless stage's active set, normals and holds wholly:
    # that stage is needed only to find a first contact.
    continues = with_friction and history is not None and bool(history.anchors_for(followed.points)[0].any())
    if continues:
        iterations, converged = 0, True
    else:
        iterations, converged = _iterate(followed, indenter, state, None)
    timings["contact"] = time.perf_counter() - start  # with a history, setting up the friction stage's solve
    stages = ["contact"]

    if with_friction and converged and (continues or state.active.any()):
        start = time.perf_counter()
        state.released[:] = False
        if history is None:  # a first frame: the skin sticks where the probe, moved rigidly, carries it
            state.targets = x + rigid_displacement(x)
        else:
            _contact_from_history(indenter, state, x, followed.points, history)
        state.slip_direction = np.zeros((len(x), 3))
        state.slip_force = np.zeros(len(x))
        state.switches = np.zeros(len(x), int)
        state.relaxation = np.full(len(x), INITIAL_SLIP_RELAXATION)
        state.last_turn = np.zeros((len(x), 3))
        state.stick = state.active.copy()  # every contact node starts stuck; return mapping lets some slip
        more, converged = _iterate(followed, indenter, state, friction)
        iterations += more
        stages.append("friction")
        timings["friction"] = time.perf_counter() - start

    start = time.perf_counter()
    try:
        field = mechanics.displacement_from_forces(followed.points, state.forces)
    except FieldRecoveryError as failure:  # a frame refused with the reason, like any unsound contact
        raise ContactError(str(failure)) from None
    # The tile's points exactly, from its double-precision compliance: the checks below hold contact nodes to
    # 0.1 um, below the single-precision recovery's error elsewhere (see assembly.RECOVERY_RESIDUAL_TOLERANCE).
    loaded = (3 * np.flatnonzero(near)[:, None] + np.arange(3)).ravel()
    field[tile.points] = (state.forces.ravel() @ tile.compliance[loaded]).reshape(-1, 3)  # it is symmetric
    top = mechanics.top_points_m + field[mechanics.top_points]
    gap = indenter.signed_distance(top)
    det_f = deformation_gradient_det(mechanics, field) if np.all(np.isfinite(field)) else np.full(1, np.nan)
    timings["displacement_field"] = time.perf_counter() - start

    def on_tile(values):  # a followed point's value on the whole tile (zero, False elsewhere)
        out = np.zeros((len(tile.points),) + values.shape[1:], values.dtype)
        out[near] = values
        return out

    active = on_tile(state.active)
    start = time.perf_counter()
    strain, averaged_det_f = deformation_under_contact(mechanics, field, tile.points_m[active])
    timings["strain"] = time.perf_counter() - start
    area = tile.nodal_area_m2
    # Pressure from the nodal reaction forces per unit (lumped) area; exact for P1 under a uniform pressure,
    # a nodal estimate for P2 (whose consistent vertex loads vanish).
    pressure = np.where(active, on_tile(state.normal_force) / area, 0.0)
    total = state.forces.sum(axis=0)
    # the whole tile's displacement (the next frame predicts the skin around its contact from it)
    surface_displacement = field[tile.points]
    pose = getattr(indenter, "pose", None)
    return ContactResult(
        in_contact=True, indentation_m=float(indentation_m), contact_force_n=total,
        normal_force_n=float(total @ indenter.beam), contact_area_m2=float(area[active].sum()),
        max_penetration_m=float(max(0.0, -gap.min())) if np.all(np.isfinite(gap)) else np.inf,
        min_contact_pressure_pa=float(pressure[active].min()) if active.any() else 0.0,
        iterations=iterations, converged=converged, min_det_f=float(det_f.min()), stages=tuple(stages),
        stage_seconds=timings, tile=tile, nodal_forces_n=on_tile(state.forces), contact_pressure_pa=pressure,
        active=active, stick=on_tile(state.stick & state.active), contact_normals=on_tile(state.normal),
        surface_displacement_m=surface_displacement, surface_points_m=tile.points_m, point_displacement_m=field,
        history=None if pose is None else history_after(pose, tile.points, tile.points_m, surface_displacement,
                                                        active),
        frictionless_nodes=int(np.count_nonzero(state.grazing & state.active)), strain=strain,
        averaged_min_det_f=averaged_det_f,
        inverted_elements=int(np.count_nonzero(det_f <= 0))), gap, followed.outside


def _contact_from_history(indenter, s: _ActiveSet, x: np.ndarray, points: np.ndarray,
                          history: ContactHistory) -> None:
    """The friction stage's first contact set when a frame continues a sequence: the skin the last frame
    left where the probe now is, not the frictionless stage's contact of the undeformed skin. After a drag of
    about the face's half-width (a slide along the 5 mm elevation) those are different skin, and starting
    from the undeformed one lets the dragged skin go. Anchored nodes are held at their anchors; other
    nodes whose predicted position (the last frame's displacement) lies inside the probe touch where they
    meet its surface. Every node without an anchor, touching now or drawn in during the iterations, sticks
    where its predicted position meets the probe: where the dragged skin touches (anchored where the
    undragged skin would, nodes drawn in pulled the drag back). Sets the stick targets of every point."""
    anchored, anchors = history.anchors_for(points)
    predicted = x + history.displacement_for(points)
    predicted[anchored] = indenter.pose.to_phantom(anchors[anchored])
    distance, normal = indenter.closest(predicted)
    touching = anchored | (distance < -PENETRATION_TOLERANCE_M)
    on_surface = predicted - distance[:, None] * normal
    s.active = touching
    s.normal[touching] = normal[touching]
    s.required[touching] = np.einsum("ij,ij->i", on_surface[touching] - x[touching], normal[touching])
    s.targets = np.where(anchored[:, None], predicted, on_surface)


def _iterate(tile: ContactTile, indenter, s: _ActiveSet, friction: Friction | None) -> tuple[int, bool]:
    """Semi-smooth active-set iterations on the condensed system until the sets stop changing, every contact
    node lies on the probe's surface (within PENETRATION_TOLERANCE_M of its closest point; a sticking node
    within it of the probe point closest to its anchor) and, with friction, every slip direction has settled
    (return mapping).

    With friction, a node on the rim of the contact can cycle: inactive, it is dragged into the probe; active,
    its adhesion tau0 (which does not vanish with the pressure) pulls it off. Such a node, penetrating again
    after it was released in this stage, is kept in contact without friction: at the rim p -> 0 and there is
    no adhesion to speak of."""
    x = tile.points_m
    n_points = len(x)
    active, rows = None, None
    no_slip = np.zeros((0, 3))  # the frictionless stage has no slip directions to keep tangential
    limit = MAX_ACTIVE_SET_ITERATIONS if friction is None else MAX_FRICTION_ITERATIONS
    slip_settled, deferred = True, 0
    for iteration in range(1, limit + 1):
        if active is None or not np.array_equal(active, np.flatnonzero(s.active)):
            active = np.flatnonzero(s.active)
            dofs = (3 * active[:, None] + np.arange(3)).ravel()
            # The compliance rows of the contact nodes (for the displacement of every followed point) and
            # their block among themselves, gathered once per active set: stick-slip iterations keep it.
            rows = tile.compliance[dofs]
            block = compliance_among(tile.compliance, active)
            system = {}
        s.normal_force[:] = 0.0
        s.forces[:] = 0.0
        if len(active):
            _solve_linear(block, x, s, active, friction, system)
        s.displacement = (s.forces[active].ravel() @ rows).reshape(n_points, 3)

        changed = False
        force_scale = max(float(np.abs(s.normal_force).max()), 1e-300)
        pulling = s.active & (s.normal_force < -1e-10 * force_scale)
        kept = pulling & ~s.released & ~s.grazing
        if (friction is not None and (iteration == 1 or not slip_settled) and kept.any()
                and deferred < MAX_DEFERRED_RELEASES):
            # The first friction solve holds every contact node at its anchor, which may be far, and until
            # the slip has settled (SLIP_SETTLING_TOLERANCE) each solve's slip forces are the last one's: the
            # pulls they cause are transients, not the state, and a node they pull off need not be released
            # (for a while: slip that does not settle may be kept from settling by the pull itself). A node
            # released once in this stage is released again at once: it is cycling, not settling.
            pulling &= ~kept
            changed = True
            deferred += 1
        if friction is not None and np.count_nonzero(pulling) > 1:
            # With friction, the node pulling hardest alone (as a non-negative least-squares solver
            # releases): the friction of a row of contact nodes pulls its neighbours off with it, and
            # releasing them all at once dropped a fifth to a third of a sweep frame's contact pressure
            # (and its drag) to nodes that came back and were carried without friction.
            strongest = np.flatnonzero(pulling)[np.argmin(s.normal_force[pulling])]
            pulling[:] = False
            pulling[strongest] = True
            changed = True
        if pulling.any():
            s.active &= ~pulling
            s.stick &= ~pulling
            s.released |= pulling
            changed = True
        deformed = x + s.displacement
        distance, normal = indenter.closest(deformed)
        # Contact on the true surface: each contact node is held on the tangent plane at the probe's point
        # closest to where the node is now, re-projected every iteration until the nodes lie on the probe.
        # A sticking node is held at the probe point closest to its anchor instead: that is where the
        # re-projection would converge, and on the fillet it need not converge there (for an anchor more
        # than a fillet radius outside the probe, a node jumped between two tangent planes for ever).
        held_at, held_distance, held_normal = deformed, distance, normal
        off_hold = np.abs(distance)
        stuck = np.flatnonzero(s.active & s.stick)  # none in the frictionless stage
        if len(stuck):
            held_at, held_distance, held_normal = deformed.copy(), distance.copy(), normal.copy()
            held_at[stuck] = s.targets[stuck]
            held_distance[stuck], held_normal[stuck] = indenter.closest(s.targets[stuck])
            # A sticking node is where it belongs when it is at that point, not merely on the probe: one
            # that began to stick in the last iteration is still held on the tangent plane of where it
            # slipped, on the surface to 0.01 um but micrometres from its point (d times the planes' angle).
            off_hold[stuck] = np.linalg.norm(
                deformed[stuck] - (s.targets[stuck] - held_distance[stuck, None] * held_normal[stuck]), axis=1)
        if _hold_on_surface(x, distance, off_hold, held_at, held_distance, held_normal, pulling, s.active,
                            s.released, s.grazing, s.stick, s.normal, s.required,
                            no_slip if friction is None else s.slip_direction, friction is not None):
            changed = True
        if friction is not None:
            mapped, unsettled = _return_mapping(tile, s, friction, deformed, pulling)
            changed |= mapped
            slip_settled = not unsettled
        if not changed:
            return iteration, True
    return limit, False


@numba.njit(cache=True)
def _hold_on_surface(x, distance, off_hold, held_at, held_distance, held_normal, pulling, active, released,
                     grazing, stick, normal, required, slip_direction, with_friction):
    """Hold every contact node, and every other node that penetrates the probe (unless it is being pulled
    off), on the tangent plane at the probe point closest to `held_at` (at `held_distance` from it, outward
    normal `held_normal`), when any of them is off the surface (`distance`: each node's own) or, for a contact
    node, off the point it is held at (`off_hold`); a node that penetrates again after it was released in this
    stage is carried without friction (see `_iterate`). Updates the state (`normal`, `required`, ...) in
    place; True when it changed."""
    n = active.shape[0]
    penetrating = np.zeros(n, np.bool_)
    moved = False
    for i in range(n):
        penetrating[i] = not active[i] and not pulling[i] and distance[i] < -PENETRATION_TOLERANCE_M
        if penetrating[i] or (active[i] and off_hold[i] > PENETRATION_TOLERANCE_M):
            moved = True
    if not moved:
        return False
    for i in range(n):
        if not (active[i] or penetrating[i]):
            continue
        along = 0.0
        for a in range(3):
            normal[i, a] = held_normal[i, a]
            along += (held_at[i, a] - held_distance[i] * held_normal[i, a] - x[i, a]) * held_normal[i, a]
        required[i] = along
        if penetrating[i]:
            active[i] = True
            if with_friction:
                grazing[i] = grazing[i] or released[i]
                stick[i] = stick[i] or not grazing[i]
        if with_friction:
            tangential = np.empty(3)
            across = 0.0
            for a in range(3):
                across += slip_direction[i, a] * normal[i, a]
            for a in range(3):
                tangential[a] = slip_direction[i, a] - across * normal[i, a]
            length = math.sqrt(tangential[0] ** 2 + tangential[1] ** 2 + tangential[2] ** 2)
            for a in range(3):
                slip_direction[i, a] = tangential[a] / length if length > 0 else 0.0
    return True


def _return_mapping(tile: ContactTile, s: _ActiveSet, friction: Friction, deformed: np.ndarray,
                    pulling: np.ndarray) -> tuple[bool, bool]:
    """Stick-slip update of one iteration (return mapping on the augmented tangential force): whether a
    node changed state or a slip direction turned (by more than SLIP_DIRECTION_TOLERANCE), and whether that
    change was still large (a state change, or a turn beyond SLIP_SETTLING_TOLERANCE).

    Each contact node's trial force xi = t + k a combines its tangential force t with how far its anchor is
    (a, tangential, from the node to the anchor), k the node's own tangential stiffness. Within the friction
    limit tau0 A + alpha lambda the node sticks; beyond it, it slips with the limit force along xi. One test
    for both states (a sticking node has a = 0, a slipping one t at the limit) keeps the sets from cycling,
    as separate force and slip tests would. A node that still goes back and forth (on the rim of a P2 contact,
    where the pressure and so its friction nearly vanish) is carried without friction, like a grazing node.
    The slip force is that of the last iteration's lambda, so that each
    linear solve stays symmetric (a frictional column alpha lambda would let a neighbour's pressure pull a rim
    node off and back on forever); the iterations go on until it has settled as well."""
    # A node that was slipping turns only part of the way to its new trial direction, and less each time its
    # turn reverses: followed in full, the directions of a whole contact in slip (a slide) flip between the
    # two sides of their anchors for ever. In full slip nothing holds the contact sideways but the probe's
    # end fillets, so a small sideways component of the friction moves it far, which turns the trial
    # directions back further still (an unstable fixed point: a gain above one, damped by the relaxation).
    return _return_mapping_kernel(friction.tau0_pa * tile.load_area_m2, friction.alpha,
                                  tile.tangential_stiffness_n_m, deformed, pulling, s.active, s.grazing, s.stick,
                                  s.normal, s.targets, s.forces, s.normal_force, s.slip_direction, s.slip_force,
                                  s.switches, s.relaxation, s.last_turn)


@numba.njit(cache=True)
def _return_mapping_kernel(adhesion_n, alpha, tangential_stiffness, deformed, pulling, active, grazing, stick,
                           normal, targets, forces, normal_force, slip_direction, slip_force, switches, relaxation,
                           last_turn):
    """`_return_mapping` node by node; updates the state arrays in place (one pass to test, one to move)."""
    n = active.shape[0]
    frictional_nodes = np.zeros(n, np.bool_)
    sticks = np.zeros(n, np.bool_)
    slips = np.zeros(n, np.bool_)
    direction = np.zeros((n, 3))
    trial = np.empty(3)
    changed = unsettled = False
    for i in range(n):
        limit = adhesion_n[i] + alpha * max(normal_force[i], 0.0)
        frictional = active[i] and not grazing[i] and not pulling[i]
        frictional_nodes[i] = frictional
        force_normal = forces[i, 0] * normal[i, 0] + forces[i, 1] * normal[i, 1] + forces[i, 2] * normal[i, 2]
        gap_normal = 0.0
        if not stick[i]:
            for a in range(3):
                gap_normal += (targets[i, a] - deformed[i, a]) * normal[i, a]
        for a in range(3):
            towards_anchor = 0.0 if stick[i] else targets[i, a] - deformed[i, a] - gap_normal * normal[i, a]
            trial[a] = forces[i, a] - force_normal * normal[i, a] + tangential_stiffness[i] * towards_anchor
        length = math.sqrt(trial[0] ** 2 + trial[1] ** 2 + trial[2] ** 2)
        if length > 0:
            for a in range(3):
                direction[i, a] = trial[a] / length
        sticks[i] = frictional and length <= limit * (1 + 1e-9)
        slips[i] = frictional and not sticks[i]
        if slips[i] and not stick[i]:
            turned = math.sqrt((direction[i, 0] - slip_direction[i, 0]) ** 2
                               + (direction[i, 1] - slip_direction[i, 1]) ** 2
                               + (direction[i, 2] - slip_direction[i, 2]) ** 2)
            if turned > SLIP_DIRECTION_TOLERANCE or abs(limit - slip_force[i]) > SLIP_DIRECTION_TOLERANCE * limit:
                changed = True
            if turned > SLIP_SETTLING_TOLERANCE or abs(limit - slip_force[i]) > SLIP_SETTLING_TOLERANCE * limit:
                unsettled = True
        if frictional and sticks[i] != stick[i]:
            changed = unsettled = True
            if sticks[i]:
                switches[i] += 1
        if frictional and switches[i] > MAX_STICK_SLIP_SWITCHES:
            grazing[i] = True
        slip_force[i] = limit
    if not changed:
        return False, False
    for i in range(n):
        continuing = slips[i] and not stick[i]
        turn = np.zeros(3)
        if continuing:
            for a in range(3):
                turn[a] = direction[i, a] - slip_direction[i, a]
            if turn[0] * last_turn[i, 0] + turn[1] * last_turn[i, 1] + turn[2] * last_turn[i, 2] < 0:
                relaxation[i] = max(relaxation[i] / 2, MIN_SLIP_RELAXATION)
            else:
                relaxation[i] = min(relaxation[i] * 1.5, INITIAL_SLIP_RELAXATION)
        for a in range(3):
            last_turn[i, a] = turn[a]
        if slips[i]:
            if stick[i]:
                for a in range(3):
                    slip_direction[i, a] = direction[i, a]
            else:
                moved = np.empty(3)
                for a in range(3):
                    moved[a] = slip_direction[i, a] + relaxation[i] * turn[a]
                length = math.sqrt(moved[0] ** 2 + moved[1] ** 2 + moved[2] ** 2)
                for a in range(3):
                    slip_direction[i, a] = moved[a] / length if length > 0 else 0.0
        if frictional_nodes[i]:
            stick[i] = sticks[i]
    return True, unsettled


def _solve_linear(block: np.ndarray, x: np.ndarray, s: _ActiveSet, active: np.ndarray,
                  friction: Friction | None, system: dict) -> None:
    """One linear solve for fixed contact and stick sets (symmetric positive definite).

    A sticking node is held wholly: normally on the probe's tangent plane, tangentially at its anchor, by a
    force of three unknown components. Every other contact node is held only normally, by lambda along nu,
    plus, while it slips, its friction force along its slip direction (known in this solve). `block` is the
    compliance among the contact nodes, (A, 3, A, 3). `system` keeps the factorised matrix between calls
    with the same `block` (the caller empties it when that changes): while the stick set and the constraint
    normals stay as well, as through most friction iterations, only the slip forces and so the right-hand
    side change."""
    normal = s.normal[active]
    stuck = s.stick[active]
    required = s.required[active]
    if friction is None:
        held_displacement = friction_force = np.zeros((len(active), 3))  # nothing sticks or slips
    else:
        held_displacement, friction_force = _held_and_friction(x, active, s.stick, s.required, s.normal, s.targets,
                                                               s.grazing, s.slip_force, s.slip_direction)
    if not (system and np.array_equal(system["stuck"], stuck) and np.array_equal(system["normal"], normal)):
        # LAPACK directly: a frame makes 20-50 of these small factorisations, and scipy's cho_factor and
        # cho_solve wrappers cost about as much as the work itself
        factor, info = _potrf(_constraint_matrix(block, normal, stuck), lower=False, clean=False,
                              overwrite_a=True)
        if info != 0:
            raise np.linalg.LinAlgError(f"the contact constraint matrix is not positive definite "
                                        f"(LAPACK potrf info {info})")
        system.update(stuck=stuck, normal=normal, factor=factor)
    rhs = _constraint_rhs(block, normal, stuck, required, held_displacement, friction_force)
    solution, info = _potrs(system["factor"], rhs, lower=False, overwrite_b=True)
    if info != 0:
        raise np.linalg.LinAlgError(f"the contact solve failed (LAPACK potrs info {info})")
    forces, normal_force = _held_and_normal_forces(solution, normal, stuck, friction_force)
    s.forces[active] = forces
    s.normal_force[active] = normal_force


@numba.njit(cache=True)
def _held_and_friction(x, active, stick, required, normal, targets, grazing, slip_force, slip_direction):
    """For the contact nodes (`active`): where a sticking node is held (on the probe's tangent plane, at its
    anchor's tangential position), and the known friction force on a slipping one, (A, 3) each."""
    held = np.zeros((active.shape[0], 3))
    friction_force = np.zeros((active.shape[0], 3))
    for k in range(active.shape[0]):
        i = active[k]
        if stick[i]:
            along = 0.0
            for a in range(3):
                along += (targets[i, a] - x[i, a]) * normal[i, a]
            for a in range(3):
                held[k, a] = required[i] * normal[i, a] + targets[i, a] - x[i, a] - along * normal[i, a]
        elif not grazing[i]:
            for a in range(3):
                friction_force[k, a] = slip_force[i] * slip_direction[i, a]
    return held, friction_force


@numba.njit(cache=True)
def _unknown_offsets(stuck):
    """Where each node's unknowns start (3 for a sticking node, 1 for another), and how many there are."""
    offset = np.empty(stuck.shape[0], np.int64)
    size = 0
    for i in range(stuck.shape[0]):
        offset[i] = size
        size += 3 if stuck[i] else 1
    return offset, size


@numba.njit(cache=True)
def _constraint_matrix(block, normal, stuck):
    """The matrix of `_solve_linear`: unknowns are the 3 force components of each sticking node and the
    normal force lambda of each other node; its rows hold a sticking node's displacement and the others'
    displacement along their normal."""
    n_nodes = stuck.shape[0]
    offset, size = _unknown_offsets(stuck)
    matrix = np.zeros((size, size))
    for i in range(n_nodes):
        oi = offset[i]
        for j in range(n_nodes):
            oj = offset[j]
            if stuck[i] and stuck[j]:
                for a in range(3):
                    for b in range(3):
                        matrix[oi + a, oj + b] = block[i, a, j, b]
            elif stuck[i]:
                for a in range(3):
                    matrix[oi + a, oj] = (block[i, a, j, 0] * normal[j, 0] + block[i, a, j, 1] * normal[j, 1]
                                          + block[i, a, j, 2] * normal[j, 2])
            elif stuck[j]:
                for b in range(3):
                    matrix[oi, oj + b] = (normal[i, 0] * block[i, 0, j, b] + normal[i, 1] * block[i, 1, j, b]
                                          + normal[i, 2] * block[i, 2, j, b])
            else:
                value = 0.0
                for a in range(3):
                    for b in range(3):
                        value += normal[i, a] * block[i, a, j, b] * normal[j, b]
                matrix[oi, oj] = value
    return matrix


@numba.njit(cache=True)
def _constraint_rhs(block, normal, stuck, required, held_displacement, friction_force):
    """Its right-hand side: a sticking node at `held_displacement`, the others at `required` along their
    normal, the known friction forces' displacement moved over."""
    n_nodes = stuck.shape[0]
    offset, size = _unknown_offsets(stuck)
    rhs = np.zeros(size)
    from_friction = np.zeros(3)
    for i in range(n_nodes):
        from_friction[:] = 0.0
        for j in range(n_nodes):
            for a in range(3):
                for b in range(3):
                    from_friction[a] += block[i, a, j, b] * friction_force[j, b]
        oi = offset[i]
        if stuck[i]:
            for a in range(3):
                rhs[oi + a] = held_displacement[i, a] - from_friction[a]
        else:
            rhs[oi] = required[i] - (normal[i, 0] * from_friction[0] + normal[i, 1] * from_friction[1]
                                     + normal[i, 2] * from_friction[2])
    return rhs


@numba.njit(cache=True)
def _held_and_normal_forces(solution, normal, stuck, friction_force):
    """Each contact node's force (A, 3) and normal force lambda (A,) from the solution of that system."""
    n_nodes = stuck.shape[0]
    offset, _ = _unknown_offsets(stuck)
    forces = np.empty((n_nodes, 3))
    normal_force = np.empty(n_nodes)
    for i in range(n_nodes):
        oi = offset[i]
        if stuck[i]:
            for a in range(3):
                forces[i, a] = solution[oi + a]
        else:
            for a in range(3):
                forces[i, a] = solution[oi] * normal[i, a] + friction_force[i, a]
        normal_force[i] = (forces[i, 0] * normal[i, 0] + forces[i, 1] * normal[i, 1] + forces[i, 2] * normal[i, 2]
                           if stuck[i] else solution[oi])
    return forces, normal_force


def element_det_f(mechanics: Mechanics, result: ContactResult) -> np.ndarray:
    """Smallest det F per element for a result (tests assert > 0 everywhere)."""
    if result.point_displacement_m is None:
        return np.ones(len(mechanics.element_points))
    return deformation_gradient_det(mechanics, result.point_displacement_m)
