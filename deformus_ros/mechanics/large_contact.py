"""Stage C, large strain: frictionless contact of the rigid probe with neo-Hookean tissue (`hyperelastic.py`).

The contact is an augmented Lagrangian on the true surface, surface to surface: its contact points are the
top-surface nodes of the contact tile and the centroids of the skin facets between them (`skin_points.py`;
a facet's centroid may lie inside the probe by the depth a flat facet on the fillet cannot avoid), each
pressed by p = max(0, lambda - k g), g its signed gap to the probe's closest point from where it is now and
lambda its multiplier, and carried to the nodes by the facet's shape functions. For fixed multipliers this
is the minimum of an energy (the tissue's strain energy plus sum p^2 / 2k), found by Newton's method with a
backtracking line search on that energy; the multipliers are then updated to p, which shrinks every loaded
point's gap about PENALTY_FACTOR times, until every loaded point is on the probe and none is inside it within
the tolerance. A point leaves contact where its pressure falls to zero and joins where it penetrates, with no
active set to cycle: an earlier active-set Newton stalled where skin is pressed round the probe's fillet,
whose curvature makes the tangent indefinite there.

The probe moves from where the last solution was (the previous frame of a sequence, or first contact) in
equal steps of at most LOAD_STEP_M, each solved to equilibrium and each starting from the last step's change
extrapolated (a secant predictor). A step whose equilibrium is not found is cut in two halves, each solved
the same way, at most MAX_LOAD_STEP_CUTS times over: where skin folds round the fillet, a millimetre is
more than Newton's basin.

Each Newton step is truncated conjugate gradients on K_T + S^T (k N N^T - p H) S (S: the contact points'
weights, H: the Hessian of the distance to the probe, the fillet's curvature), stopped where a direction of
negative curvature appears, so it is a descent direction even where that tangent is indefinite. It is
preconditioned by the exact inverse of the *linear* stiffness plus the penalty (its factorisation and the
tile's condensed compliance, both precomputed for the linear model; Woodbury): K_T changes every iteration
but is never factorised (the default mesh's factorisation takes seconds). A step is shortened until no
element inverts (J > 0 at every quadrature point) and the energy falls.

A solution is returned only when it is converged: the residual below RESIDUAL_TOLERANCE of the contact
force, every loaded point on the probe within PENETRATION_TOLERANCE_M, no point inside it, and the load
balance (contact force against the support's reaction) closed to LOAD_BALANCE_TOLERANCE. Anything else --
too deep, an element that would invert, no convergence -- is a ContactError that says what and where,
never a NaN.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy.spatial.transform import Rotation, Slerp

from ..backprojection import BackProjection, back_project
from ..pose import Pose
from ..scene import Probe, Scene
from .assembly import Mechanics
from .condensation import TILE_MARGIN_M, contact_tile
from .contact import (MAX_TILE_ATTEMPTS, PENETRATION_TOLERANCE_M, ContactError, ContactResult,
                      ProbeIndenter, reachable_region, solve_contact)
from .fields import deformation_gradient_det, deformation_under_contact
from .hyperelastic import NeoHookean, element_moduli, model_for, model_with_moduli
from .skin_points import skin_contact_points

# The probe moves at most this far between two equilibria (first contact -> pose, or frame -> frame).
LOAD_STEP_M = 1e-3
# A load step that fails is halved, and its halves too, down to LOAD_STEP_M / 2^MAX_LOAD_STEP_CUTS: a step
# that fails even so has cost at most 2^(MAX_LOAD_STEP_CUTS + 1) - 1 failed attempts before it is refused.
MAX_LOAD_STEP_CUTS = 2
MAX_NEWTON_ITERATIONS = 40  # per load step
RESIDUAL_TOLERANCE = 1e-7  # |projected residual| / |contact force|
LOAD_BALANCE_TOLERANCE = 1e-6  # |contact force + support reaction| / |contact force|
# Intermediate load steps only need to be a good start for the next one.
INTERMEDIATE_RESIDUAL_TOLERANCE, INTERMEDIATE_PENETRATION_M = 1e-4, 1e-5
# Each tangent solve is as accurate as the Newton iterate is close (Eisenstat-Walker): loose far from the
# solution, tight near it, so Newton keeps its rate without paying for precision it throws away.
KRYLOV_TOLERANCE_RANGE = (1e-6, 0.1)
# ... and no tighter than it takes to bring the residual this far under the minimisation's own tolerance:
# near the solution Newton's rate would otherwise buy digits that the next multiplier update discards (the
# last step of a minimisation solved the tangent to 1e-6 where 1e-2 reached the tolerance).
KRYLOV_TARGET_MARGIN = 0.1
MAX_KRYLOV_ITERATIONS = 200
MIN_STEP_FRACTION = 2.0 ** -10
# The fractions of a Newton step at which the line search's model is evaluated: fine near the start (where a
# node touching the probe can stop a step short) and along the whole step.
MODEL_FRACTIONS = np.unique(np.concatenate([np.geomspace(MIN_STEP_FRACTION, 1.0, 41),
                                            np.linspace(0.025, 1.0, 40)]))
# The augmented Lagrangian's first penalty per node, in units of the tile's mean stiffness diagonal: each
# multiplier update shrinks a loaded node's gap about this many times where the tissue is as stiff as there.
PENALTY_FACTOR = 10.0
# A multiplier update that leaves the largest gap above this fraction of the last one raises the penalty by
# PENALTY_FACTOR (to at most PENALTY_FACTOR^4 x the stiffness diagonal).
PENALTY_GROWTH_TRIGGER = 0.25
# The stiffness diagonal that scales the penalty has its volumetric modulus at most its value at this Poisson
# ratio (the same shear modulus): where tissue is stiffer in volume the diagonal is no measure of what the
# skin feels (`_penalty_stiffness_diagonal`).
PENALTY_POISSON_CAP = 0.45
MAX_MULTIPLIER_UPDATES = 30
# Deeper than this fraction of the phantom's depth the probe's fillet would press a third of the block
# flat: refused rather than attempted.
MAX_INDENTATION_FRACTION = 0.4
STAGE = "contact_neo_hookean"


@dataclass(frozen=True, eq=False)
class _State:
    """One Newton iterate and what is evaluated there (gradient None: an element is inverted; tangent None
    until a Newton step from it needs it)."""
    u: np.ndarray
    force: np.ndarray
    tangent: object
    energy: float
    gradient: np.ndarray | None
    pressure_n: np.ndarray
    normal: np.ndarray
    min_j: float


@dataclass(frozen=True, eq=False)
class Equilibrium:
    """A solved frame's state, the start of the next frame of a sequence."""
    pose: Pose
    displacement: np.ndarray  # (n_dofs,) over all DOFs
    contact_force_n: np.ndarray  # (P,) each mesh point's normal contact force: the next solve's multipliers
    tile_index: tuple | None = None  # the tile it was solved on, and its contact points' forces (Q,): the
    contact_point_force_n: np.ndarray | None = None  # next solve's multipliers where it uses the same tile
    penalty_n_m: float | None = None  # the penalty its multipliers settled with: the next solve's first one there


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
        start = Equilibrium(back_projection.reference_pose, np.zeros(model.n_dofs),
                            np.zeros(len(mechanics.points_m)))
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
        solver = _TileSolver(mechanics, model, tile, scene.probe.fillet_radius_m,
                             _penalty_stiffness_diagonal(mechanics, scene))
        if start.tile_index == tile.index:
            pressure = start.contact_point_force_n.copy()
        else:
            pressure = solver.on_points(start.contact_force_n[tile.points])
        u = start.displacement.copy()
        increment = None  # the last load step's change; the path's steps are equal, so it predicts the next
        predictor_prepare = 0.0  # condensing a tile for the linear predictor: preparation, not this stage
        step_from = start.pose
        for step, (step_pose, last) in enumerate(_pose_path(start.pose, pose, scene.probe)):
            if increment is None:
                increment, condensing = _linear_increment(mechanics, scene, tile, start.pose, step_pose)
                predictor_prepare += condensing
                if increment is not None:
                    increment = increment[0], solver.on_points(increment[1])
            guess = (u, pressure) if increment is None else solver.predicted(u, pressure, *increment)
            if step == 0 and last and start.tile_index == tile.index:
                # A frame one load step from the last (a sequence at tracker rate) starts from the penalty
                # that closed the last frame's gaps: starting lower would spend a multiplier update (a
                # minimisation, a second or more) finding it again. Not over several steps: measured, the
                # last frame's penalty is too stiff for their first ones (12 mm from 8 mm in 1 mm steps:
                # 120 Newton iterations against 100).
                solver.penalty_n_m = start.penalty_n_m
            solved_u, solved_pressure = solver.load_step(scene.probe, step_from, step_pose, (u, pressure), guess,
                                                         last, MAX_LOAD_STEP_CUTS)
            increment = solved_u - u, solved_pressure - pressure
            u, pressure, step_from = solved_u, solved_pressure, step_pose
        timings[STAGE] = timings.get(STAGE, 0.0) + time.perf_counter() - clock - predictor_prepare
        if predictor_prepare:
            timings["contact_prepare"] = timings.get("contact_prepare", 0.0) + predictor_prepare
        field = u[mechanics.point_dofs]
        gap, _ = indenter.closest(top + field[mechanics.top_points])
        penetrating = tile.outside & (gap < -PENETRATION_TOLERANCE_M)
        if not penetrating.any():
            result = solver.result(indenter, u, pressure, back_projection.indentation_m, solver.iterations, gap,
                                   timings)
            contact_force = np.zeros(len(mechanics.points_m))
            contact_force[tile.points] = solver.contact_points.T @ pressure
            return result, Equilibrium(pose, u, contact_force, tile.index, pressure, solver.penalty_n_m)
        lower = np.minimum(lower, top[penetrating, :2].min(axis=0) - TILE_MARGIN_M)
        upper = np.maximum(upper, top[penetrating, :2].max(axis=0) + TILE_MARGIN_M)
    raise ContactError(f"neo-Hookean contact: the skin outside the largest contact tile penetrates the probe by "
                       f"{-gap.min() * 1e3:.3g} mm")


def _linear_increment(mechanics: Mechanics, scene: Scene, tile, from_pose: Pose, to_pose: Pose):
    """The linear model's change of displacement (n_dofs,) and of each tile point's contact force (B,) when
    the probe moves between two poses, frictionless: the first load step's predictor. Its active set is
    found on the condensed tile in milliseconds, where each neo-Hookean Newton iteration takes a second.
    None where the linear model refuses a pose (too deep for it). Returned with the seconds the linear
    solves spent condensing tiles."""
    states, prepared = [], 0.0
    for pose in (from_pose, to_pose):
        projection = back_project(scene.probe, scene.skin, pose)
        displacement, force = np.zeros(mechanics.point_dofs.max() + 1), np.zeros(len(mechanics.points_m))
        if projection.in_contact and projection.indentation_m > 0:
            try:
                linear = solve_contact(mechanics, scene.probe, pose, projection, None)
            except ContactError:
                return None, prepared
            # Its own checks (an inverted element, say) do not matter here: it is only a first guess, and
            # the neo-Hookean solution is checked on its own.
            prepared += linear.stage_seconds.get("contact_prepare", 0.0)
            displacement[mechanics.point_dofs] = linear.point_displacement_m
            force[linear.tile.points] = np.linalg.norm(linear.nodal_forces_n, axis=1)
        states.append((displacement, force[tile.points]))
    return (states[1][0] - states[0][0], states[1][1] - states[0][1]), prepared


def prepare_large_contact(mechanics: Mechanics, scene: Scene) -> None:
    """Build what every neo-Hookean frame uses -- the model, the penalty's stiffness diagonal -- once, ahead
    of the first frame."""
    model_for(mechanics, scene)
    _penalty_stiffness_diagonal(mechanics, scene)


def _penalty_stiffness_diagonal(mechanics: Mechanics, scene: Scene) -> np.ndarray:
    """The linear stiffness's diagonal (n_dofs,) with each element's volumetric modulus at most its value at
    PENALTY_POISSON_CAP, built once per process and mechanics. A node's diagonal is its stiffness with every
    other node held, so that its own elements change volume: near incompressibility that is the lambda term,
    which a point pressed into the skin does not feel (the tissue round it flows). On the coarse quadratic
    mesh's contact tile at nu 0.499 the diagonal is 150 x the points' own stiffness (the mean of 1 / their
    condensed compliance), where a penalty scaled by it was refused at 4 mm; capped, 3.9 x, near its 3.6 x at
    nu 0.45. Tissue up to the cap -- every shipped scene -- keeps the stiffness's own diagonal."""
    if "penalty_diagonal" not in mechanics._runtime:
        young, poisson = element_moduli(mechanics, scene)
        if poisson.max() <= PENALTY_POISSON_CAP:
            diagonal = mechanics.stiffness.diagonal()
        else:
            capped = poisson > PENALTY_POISSON_CAP
            shear_pa = young / (2 * (1 + poisson))
            young = np.where(capped, 2 * shear_pa * (1 + PENALTY_POISSON_CAP), young)
            poisson = np.minimum(poisson, PENALTY_POISSON_CAP)
            capped_model = model_with_moduli(mechanics, young, poisson)
            diagonal = capped_model.evaluate(np.zeros(capped_model.n_dofs))[1].diagonal()
        mechanics._runtime["penalty_diagonal"] = diagonal
    return mechanics._runtime["penalty_diagonal"]


def _truncated_cg(hessian, rhs: np.ndarray, precondition, tolerance: float) -> np.ndarray:
    """Preconditioned conjugate gradients on H x = rhs from x = 0, to |residual| <= tolerance |rhs|, stopped
    early where a direction of non-positive curvature appears (Steihaug): then the iterate so far, or the
    preconditioned rhs if that is the first direction. Every iterate lowers the quadratic model, so either is
    a descent direction for a gradient -rhs."""
    x = np.zeros_like(rhs)
    residual = rhs.copy()
    z = precondition(residual)
    direction, rz = z.copy(), float(residual @ z)
    stop = tolerance * np.linalg.norm(rhs)
    for _ in range(MAX_KRYLOV_ITERATIONS):
        hd = hessian(direction)
        curvature = float(direction @ hd)
        if not curvature > 0:
            return x if x.any() else z
        alpha = rz / curvature
        x += alpha * direction
        residual -= alpha * hd
        if np.linalg.norm(residual) <= stop:
            break
        z = precondition(residual)
        rz_next = float(residual @ z)
        direction = z + (rz_next / rz) * direction
        rz = rz_next
    return x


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


def _pressure_forces(contact_points: sp.csr_matrix, point_forces_n: np.ndarray) -> np.ndarray:
    """The contact points' forces (Q x 3) on the tile's points (B x 3) as a pressure reads them: each point's
    force shared among its nodes by the magnitudes of its weights. A quadratic facet weighs its corners -1/9
    at its centroid, so the consistent nodal forces S^T f of points that all press can pull at a corner node
    (measured: -9.6 kPa at the coarse P2 mesh's 2 mm frame, with every contact point pressing); a linear
    facet's weights are positive and sum to 1, so there this is S^T f itself."""
    share = abs(contact_points)
    share = sp.diags(1.0 / np.asarray(share.sum(axis=1)).ravel()) @ share
    return share.T @ point_forces_n


def _pose_path(start: Pose, end: Pose, probe: Probe):
    """Poses from `start` (excluded) to `end` (included), no two further apart than LOAD_STEP_M at any point
    of the probe face; each with whether it is the last."""
    rotations = Rotation.from_matrix(np.stack([start.rotation, end.rotation]))
    angle = float((rotations[1] * rotations[0].inv()).magnitude())
    reach = np.linalg.norm(end.position_m - start.position_m) + angle * probe.face_length_m / 2
    steps = max(1, int(np.ceil(reach / LOAD_STEP_M)))
    for k in range(1, steps + 1):
        yield (end, True) if k == steps else (_pose_between(start, end, k / steps), False)


def _pose_between(start: Pose, end: Pose, t: float) -> Pose:
    """The pose a fraction t of the way from `start` to `end` (position linear, rotation slerped)."""
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([start.rotation, end.rotation])))
    return Pose(start.position_m + t * (end.position_m - start.position_m), slerp([t]).as_matrix()[0])


class _TileSolver:
    """Newton iterations for one mechanics, neo-Hookean model and contact tile."""

    def __init__(self, mechanics: Mechanics, model: NeoHookean, tile, fillet_radius_m: float,
                 stiffness_diagonal: np.ndarray):
        self.mechanics, self.model, self.tile = mechanics, model, tile
        self.free = np.zeros(model.n_dofs, dtype=bool)
        self.free[mechanics.free_dofs] = True
        self.tile_dofs = mechanics.point_dofs[tile.points]  # (B, 3)
        self.contact_points, self.chord_allowance_m = skin_contact_points(mechanics, tile, fillet_radius_m)
        self.factor = mechanics.recovery_factor()
        stiffness_scale_n_m = float(stiffness_diagonal[self.tile_dofs].mean())
        self.first_penalty_n_m = self.penalty_n_m = PENALTY_FACTOR * stiffness_scale_n_m
        self.max_penalty_n_m = PENALTY_FACTOR ** 4 * stiffness_scale_n_m
        # Below this residual a state counts as unloaded: the force that moves a node by a micrometre.
        self.force_floor_n = stiffness_scale_n_m * 1e-6
        self.iterations = 0  # Newton iterations spent, in failed load steps too
        self._evaluated = None  # the tissue's last evaluation, (u, force, tangent or None, energy, min J)

    def on_points(self, node_values: np.ndarray) -> np.ndarray:
        """Per-tile-point values (B,) as per-contact-point ones (Q,): the points' own, 0 between them."""
        out = np.zeros(self.contact_points.shape[0])
        out[:len(node_values)] = node_values
        return out

    def _gaps(self, indenter, positions: np.ndarray, points=slice(None)):
        """Each contact point's gap to the probe (its distance plus its chord allowance) and the probe's
        normal there, for the contact points `points` at `positions`."""
        distance, normal = indenter.closest(positions)
        return distance + self.chord_allowance_m[points], normal

    def _contact_positions(self, u: np.ndarray) -> np.ndarray:
        """Where each contact point (Q x 3) is at displacement `u`."""
        return self.contact_points @ (self.tile.points_m + u[self.tile_dofs])

    # ---------------------------------------------------------------------------------- one load step
    def predicted(self, u, pressure_n, u_increment, pressure_increment):
        """The next load step's start extrapolated from the last step's change (a secant predictor), or the
        last equilibrium itself where the extrapolation would invert an element."""
        guess = u + u_increment
        _, _, energy, min_j = self._tissue(guess, tangent=False)
        if not (min_j > 0 and np.isfinite(energy)):
            return u, pressure_n
        return guess, np.maximum(pressure_n + pressure_increment, 0.0)

    def load_step(self, probe: Probe, from_pose: Pose, to_pose: Pose, start, guess, final: bool,
                  cuts_left: int) -> tuple[np.ndarray, np.ndarray]:
        """The equilibrium at `to_pose` (`equilibrium` from `guess`). Where it is not found, the step from
        the equilibrium `start` (displacement, contact point forces) at `from_pose` is cut in two halves,
        each solved the same way, with `cuts_left` more cuts allowed; the last failure is raised."""
        try:
            return self.equilibrium(ProbeIndenter(probe, to_pose), *guess, final=final)
        except ContactError as failure:
            if cuts_left == 0:
                raise ContactError(f"{failure} (with the load step halved {MAX_LOAD_STEP_CUTS} times, to "
                                   f"{LOAD_STEP_M / 2 ** MAX_LOAD_STEP_CUTS * 1e3:g} mm)") from None
        # The failed attempt may have stiffened the penalty in vain, or started from one too stiff for Newton
        # (the last frame's, or one an earlier step grew): the halves start from the frame's first one.
        # Measured: from the step's own, the default mesh's 12 mm frame (from 8 mm) fails 10.5 -> 10.75 mm
        # at 10 x the first, and the vein scene's 14 mm frame (100 x the first, carried from 13 mm) fails.
        self.penalty_n_m = self.first_penalty_n_m
        middle = _pose_between(from_pose, to_pose, 0.5)
        half = self.load_step(probe, from_pose, middle, start, start, False, cuts_left - 1)
        guess = self.predicted(*half, half[0] - start[0], half[1] - start[1])
        return self.load_step(probe, middle, to_pose, half, guess, final, cuts_left - 1)

    def equilibrium(self, indenter: ProbeIndenter, u: np.ndarray, pressure_n: np.ndarray,
                    final: bool) -> tuple[np.ndarray, np.ndarray]:
        """The equilibrium against the probe at `indenter`, from displacement `u` (n_dofs,) and each contact
        point's normal force `pressure_n` (Q,) as the first multipliers. Returns the displacement and the
        contact points' forces."""
        residual_tolerance = RESIDUAL_TOLERANCE if final else INTERMEDIATE_RESIDUAL_TOLERANCE
        penetration_tolerance = PENETRATION_TOLERANCE_M if final else INTERMEDIATE_PENETRATION_M
        multiplier, violation = pressure_n.copy(), np.inf
        # While the multipliers are still far off, minimising for them to the last digit is wasted: each
        # minimisation is as accurate as the gaps are closed (an inexact augmented Lagrangian), and the
        # multipliers that close them are minimised to `residual_tolerance` once more before they count.
        inner_tolerance = max(residual_tolerance, INTERMEDIATE_RESIDUAL_TOLERANCE)
        for _ in range(MAX_MULTIPLIER_UPDATES):
            u = self._minimise(indenter, u, multiplier, inner_tolerance)
            gap, _ = self._gaps(indenter, self._contact_positions(u))
            pressure_n = np.maximum(multiplier - self.penalty_n_m * gap, 0.0)
            off_surface = (pressure_n > 0) & (np.abs(gap) > penetration_tolerance)
            settled = not (off_surface.any() or (gap < -penetration_tolerance).any())
            if settled and inner_tolerance > residual_tolerance:
                inner_tolerance = residual_tolerance
                continue
            last_violation, violation = violation, max(float(np.abs(gap[pressure_n > 0]).max(initial=0.0)),
                                                       float(-gap.min()))
            if violation > PENALTY_GROWTH_TRIGGER * last_violation and not (settled and final):
                # Where the tissue under the probe is much stiffer than at the skin (a stiff inclusion close
                # below), the gaps shrink slowly: a stiffer penalty speeds them up. Not once a frame's gaps
                # are closed: the next frame may start from its penalty, and one raised tenfold there cost
                # frames 0.1 mm apart from 2.6 mm on the default mesh 15-24 Newton iterations against 6-8.
                # An intermediate step keeps the rule: the deep frames' paths were measured with it.
                self.penalty_n_m = min(self.penalty_n_m * PENALTY_FACTOR, self.max_penalty_n_m)
            if settled:
                unloaded_gap, _ = self._gaps(indenter, self._contact_positions(np.zeros_like(u)))
                if not pressure_n.any() and (unloaded_gap >= -penetration_tolerance).all():
                    u = np.zeros_like(u)  # nothing loads the tissue: its stress-free state, exactly
                return u, pressure_n
            multiplier = pressure_n
            inner_tolerance = float(np.clip(residual_tolerance * violation / penetration_tolerance,
                                            residual_tolerance, inner_tolerance))
        raise ContactError(f"neo-Hookean contact: the contact forces did not settle in {MAX_MULTIPLIER_UPDATES} "
                           f"multiplier updates (gap up to {np.abs(gap[pressure_n > 0]).max(initial=0) * 1e3:.2g} "
                           "mm at a loaded node)")

    def _tissue(self, u, tangent: bool):
        """The model's evaluation at `u` (internal force, tangent or None, strain energy, min J), the last
        one reused where `u` is the same array: a minimisation starts where the last multiplier update's
        ended, and a trial point's tangent is needed only if it is not yet the answer. An evaluation with
        the tangent has the same force, energy and min J to the bit as one without."""
        last = self._evaluated
        if last is None or last[0] is not u or (tangent and last[2] is None):
            last = self._evaluated = (u, *self.model.evaluate(u, tangent=tangent))
        return last[1:]

    def _state(self, indenter, u, multiplier, tangent: bool):
        """Everything Newton needs at `u` for the multipliers: internal force, tangent (or None), the
        augmented energy, its gradient over the free DOFs, and each tile node's contact force and normal."""
        force, matrix, energy, min_j = self._tissue(u, tangent)
        gap, normal = self._gaps(indenter, self._contact_positions(u))
        pressure_n = np.maximum(multiplier - self.penalty_n_m * gap, 0.0)
        if not (min_j > 0 and np.isfinite(energy)):
            return _State(u, force, matrix, np.inf, None, pressure_n, normal, min_j)
        energy += float(pressure_n @ pressure_n) / (2 * self.penalty_n_m)
        gradient = force.copy()
        gradient[self.tile_dofs] -= self.contact_points.T @ (pressure_n[:, None] * normal)
        gradient[~self.free] = 0.0
        return _State(u, force, matrix, energy, gradient, pressure_n, normal, min_j)

    def _minimise(self, indenter, u, multiplier, residual_tolerance) -> np.ndarray:
        """Newton's method with a backtracking line search on the augmented energy for fixed multipliers."""
        state = self._state(indenter, u, multiplier, tangent=False)
        if state.gradient is None:
            raise ContactError(f"neo-Hookean contact: the start of a load step has an inverted element (min J "
                               f"{state.min_j:.3g})")
        for iteration in range(MAX_NEWTON_ITERATIONS + 1):
            total = np.linalg.norm((state.pressure_n[:, None] * state.normal).sum(axis=0))
            residual = float(np.linalg.norm(state.gradient))
            if residual <= residual_tolerance * max(total, self.force_floor_n):
                return state.u
            if iteration == MAX_NEWTON_ITERATIONS:
                break
            self.iterations += 1
            if state.tangent is None:
                state = self._state(indenter, state.u, multiplier, tangent=True)
            step, precondition = self._newton_step(indenter, state, residual / max(total, self.force_floor_n),
                                                   residual_tolerance)
            accepted = self._line_search(indenter, state, step, multiplier)
            if accepted is None:  # the truncated Newton step misled: the preconditioned gradient descends
                accepted = self._line_search(indenter, state, -precondition(state.gradient), multiplier)
            if accepted is None:
                raise ContactError(
                    f"neo-Hookean contact: no step down to {MIN_STEP_FRACTION:.2g} of the Newton update or of the "
                    "gradient lowers the energy without inverting an element, at a residual of "
                    f"{residual / max(total, self.force_floor_n):.2g} of the contact force: the deformation is "
                    "beyond the model's reach")
            state = accepted
        raise ContactError(f"neo-Hookean contact did not converge in {MAX_NEWTON_ITERATIONS} Newton iterations "
                           f"(residual {residual / max(total, self.force_floor_n):.2g} of the contact force)")

    def _newton_step(self, indenter, state, relative_residual: float, residual_tolerance: float):
        """The Newton step of the augmented energy by truncated conjugate gradients: a descent direction
        even where the tangent is not positive definite (the probe's curvature term can make it so), solved
        as far as the minimisation to `residual_tolerance` needs (KRYLOV_TARGET_MARGIN). Returned with the
        preconditioner."""
        loaded = state.pressure_n > 0
        normal, weights = state.normal[loaded], self.contact_points[loaded]
        curvature = _curvature_stiffness(indenter, self._contact_positions(state.u)[loaded],
                                         state.pressure_n[loaded])
        point_stiffness = self.penalty_n_m * normal[:, :, None] * normal[:, None, :] - curvature
        dofs, weights_t = self.tile_dofs, weights.T.tocsr()

        def hessian(vector):  # K_T + S^T (k N N^T - lambda H) S, over the free DOFs
            out = state.tangent @ vector
            out[dofs] += weights_t @ np.einsum("iab,ib->ia", point_stiffness, weights @ vector[dofs])
            return np.where(self.free, out, 0.0)

        enough = KRYLOV_TARGET_MARGIN * residual_tolerance / relative_residual
        tolerance = float(np.clip(max(relative_residual, enough), *KRYLOV_TOLERANCE_RANGE))
        precondition = self._preconditioner(normal, loaded)
        return _truncated_cg(hessian, -state.gradient, precondition, tolerance), precondition

    def _first_fraction(self, indenter, state, step, multiplier) -> float:
        """The fraction of the step where a model of the energy is lowest: the tissue's quadratic model (its
        force and tangent at the start) plus the contact energy evaluated exactly at each of MODEL_FRACTIONS.
        A node that touches or leaves the probe along the step puts a kink in the energy, where Newton's
        quadratic model fails and halving the step wastes evaluations of the whole mesh; this finds it from
        the tile's nodes alone."""
        linear = float(state.force @ step)  # the step is zero on the fixed DOFs
        quadratic = float(step @ (state.tangent @ step))
        start, motion = self._contact_positions(state.u), self.contact_points @ step[self.tile_dofs]
        # Only a point that can press along the step (its gap below what it moves plus lambda / k) adds energy.
        gap_now, _ = self._gaps(indenter, start)
        can_press = gap_now - np.linalg.norm(motion, axis=1) < multiplier / self.penalty_n_m
        points = start[can_press][None] + MODEL_FRACTIONS[:, None, None] * motion[can_press][None]
        gap, _ = self._gaps(indenter, points.reshape(-1, 3), np.tile(np.flatnonzero(can_press), len(MODEL_FRACTIONS)))
        pressure = np.maximum(multiplier[can_press][None]
                              - self.penalty_n_m * gap.reshape(len(MODEL_FRACTIONS), -1), 0.0)
        energy = (MODEL_FRACTIONS * linear + 0.5 * MODEL_FRACTIONS ** 2 * quadratic
                  + (pressure ** 2).sum(axis=1) / (2 * self.penalty_n_m))
        return float(MODEL_FRACTIONS[np.argmin(energy)])

    def _line_search(self, indenter, state, step, multiplier):
        """The step from where the energy's model is lowest (`_first_fraction`), halved until it inverts no
        element and lowers the augmented energy enough (Armijo); where the energy's change is below its
        rounding, one that lowers the gradient. None if there is none."""
        slope = float(step @ state.gradient)
        fraction = self._first_fraction(indenter, state, step, multiplier)
        while fraction >= MIN_STEP_FRACTION:
            trial = self._state(indenter, state.u + fraction * step, multiplier, tangent=False)
            if trial.gradient is not None:
                change = trial.energy - state.energy
                if change <= 1e-4 * fraction * slope or (
                        abs(change) <= 1e-12 * abs(state.energy)
                        and np.linalg.norm(trial.gradient) < np.linalg.norm(state.gradient)):
                    return trial
            fraction /= 2
        return None

    # ---------------------------------------------------------------------------------- linear algebra
    def _back_solve(self, vector: np.ndarray) -> np.ndarray:
        out = np.zeros(self.model.n_dofs)
        out[self.free] = self.factor.solve(vector[self.free])
        return out

    def _preconditioner(self, normal: np.ndarray, loaded: np.ndarray):
        """The exact inverse of the linear stiffness plus the penalty along the loaded contact points'
        normals (Woodbury, with the tile's condensed compliance): K_T differs from it only by the tissue's
        nonlinearity, so conjugate gradients need few iterations."""
        # W (L x 3B): each loaded point's normal displacement per tile DOF; W C W^T + I / k its compliance.
        weights = self.contact_points[loaded].tocoo()
        n_tile = len(self.tile.points)
        rows = np.repeat(weights.row, 3)
        columns = (3 * weights.col[:, None] + np.arange(3)).ravel()
        values = (weights.data[:, None] * normal[weights.row]).ravel()
        projection = sp.csr_matrix((values, (rows, columns)), shape=(int(loaded.sum()), 3 * n_tile))
        if not projection.shape[0]:
            return self._back_solve
        coupling = projection @ (projection @ self.tile.compliance).T
        coupling_factor = scipy.linalg.cho_factor(coupling + np.eye(len(coupling)) / self.penalty_n_m)
        dofs = self.tile_dofs.ravel()

        def precondition(vector):
            y = self._back_solve(vector)
            correction = scipy.linalg.cho_solve(coupling_factor, projection @ y[dofs])
            load = np.zeros(self.model.n_dofs)
            load[dofs] = projection.T @ correction
            return y - self._back_solve(load)
        return precondition

    # ---------------------------------------------------------------------------------- the result
    def result(self, indenter, u, pressure_n, indentation_m, iterations, top_gap, timings) -> ContactResult:
        """The converged state as a ContactResult: each tile point's force, the contact points' forces p n
        it carries (S^T p n), checked against the support's reaction."""
        mechanics, tile = self.mechanics, self.tile
        force, _, _, _ = self._tissue(u, tangent=False)
        x = tile.points_m + u[self.tile_dofs]
        _, normal = indenter.closest(x)
        point_gap, point_normal = self._gaps(indenter, self._contact_positions(u))
        point_forces = pressure_n[:, None] * point_normal
        forces = self.contact_points.T @ point_forces
        active = np.linalg.norm(forces, axis=1) > 0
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
        pressed = _pressure_forces(self.contact_points, point_forces)
        pressure = np.einsum("ij,ij->i", pressed, normal) / area
        det_f = deformation_gradient_det(mechanics, field)
        clock = time.perf_counter()
        strain, averaged_det_f = deformation_under_contact(mechanics, field, tile.points_m[active])
        timings["strain"] = time.perf_counter() - clock
        return ContactResult(
            in_contact=True, indentation_m=float(indentation_m), contact_force_n=total,
            normal_force_n=float(total @ indenter.beam), contact_area_m2=float(area[active].sum()),
            max_penetration_m=float(max(0.0, -top_gap.min(), -point_gap.min())),
            max_facet_penetration_m=float(max(0.0, -point_gap[len(tile.points):].min(initial=np.inf))),
            min_contact_pressure_pa=
            float(pressure[active].min()) if active.any() else 0.0, iterations=iterations, converged=True,
            min_det_f=float(det_f.min()), stages=tuple(timings), stage_seconds=dict(timings), tile=tile,
            nodal_forces_n=forces, contact_pressure_pa=pressure, active=active,
            stick=np.zeros(len(active), dtype=bool), contact_normals=normal, surface_displacement_m=x - tile.points_m,
            surface_points_m=tile.points_m, point_displacement_m=field,
            strain=strain, averaged_min_det_f=averaged_det_f,
            inverted_elements=int(np.count_nonzero(det_f <= 0)))
