"""Stages B–D per pose: back-projection -> contact solve -> deformed scatterers -> B-mode.

A Simulator runs a sequence: friction remembers where the skin stuck to the probe from one deformed frame
to the next (`mechanics/friction.py`), so a frame depends on the poses before it; `forget_contact` starts a
new sequence. The same pose sequence gives bit-identical frames.

"Simulate only what the scene calls for": each effect in the scene's `effects` is `on`, `off` or `auto`, and
`auto` is decided from the scene and the pose (see `resolve_effects`). A rigid scene builds no mesh; a probe
out of contact solves nothing; a frictionless scene does no friction work; an unchanged pose reuses the last
contact solution. Every frame lists the stages that ran and their times.
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from . import imaging
from .coupling import coupled_elements
from .deformation import ScattererCache, deformed_field_of_view, warm_up as deformation_warm_up
from .pose import Pose, PoseError
from .scatterers import fetch_box, fetch_field_of_view, field_of_view_box
from .scene import PRESETS, Scene, SceneError

# A pose whose probe-face centre is further than this from the phantom cannot be a scan of it.
MAX_DISTANCE_FROM_PHANTOM_M = 0.05
# A frame whose friction stage carried more than this share of its contact nodes without friction (nodes
# cycling in and out of contact or between stick and slip) has a drag that cannot be trusted: flagged.
MAX_FRICTIONLESS_SHARE = 0.15
# A beam tilted further than this from straight down (-z) does not look into the tissue.
MAX_BEAM_TILT_DEG = 80.0


@dataclass(frozen=True)
class Effects:
    deformation: bool
    friction: bool
    fov_expansion: bool
    elevation: bool
    attenuation: bool
    compounding: bool


def resolve_effects(scene: Scene, in_contact: bool) -> Effects:
    """`auto` -> on where the scene and the pose make the effect matter, off where it would change nothing."""
    choice = scene.effects

    def decide(name: str, matters: bool) -> bool:
        return matters if choice[name] == "auto" else choice[name] == "on"

    deformation = decide("deformation", in_contact) and in_contact
    return Effects(
        deformation=deformation,
        # The large-strain model is frictionless: friction never runs with it.
        friction=(deformation and scene.mechanics.model != "neo_hookean"
                  and decide("friction", not scene.friction.frictionless)),
        fov_expansion=deformation and decide("fov_expansion", True),
        elevation=decide("elevation", True),
        attenuation=decide("attenuation", scene.acquisition.attenuation_db_cm_mhz > 0),
        compounding=decide("compounding", scene.acquisition.n_plane_waves > 1),
    )


@dataclass(frozen=True)
class Frame:
    bmode: np.ndarray  # (H, W) uint8
    envelope: np.ndarray  # (H, W) float32
    x_m: np.ndarray  # (W,) lateral pixel centres, probe frame
    z_m: np.ndarray  # (H,) depth pixel centres, row 0 nearest the probe face
    angles_rad: np.ndarray  # the plane waves that were compounded
    fs_hz: float  # RF sampling frequency
    stages: tuple[str, ...]
    stage_seconds: dict[str, float]
    indentation_m: float
    contact_force_n: np.ndarray | None  # total force of the probe on the tissue, phantom frame
    # Torque of that force about the probe-face centre (pose.position_m), phantom frame, N m.
    contact_torque_n_m: np.ndarray | None
    contact_area_m2: float
    max_displacement_m: float
    scatterers_probe_m: np.ndarray  # (N, 3) what was imaged, probe frame
    amplitudes: np.ndarray  # (N,)
    pose: Pose
    reference_pose: Pose
    effects: Effects
    displacement_at: Callable[[np.ndarray], np.ndarray] | None = field(default=None, repr=False)
    strain: float = 0.0  # see Deformation.strain
    beyond_linear_limit: bool = False  # see Deformation.beyond_linear_limit
    friction_incomplete: bool = False  # see Deformation.friction_incomplete
    facet_penetration_m: float = 0.0  # see Deformation.facet_penetration_m
    inverted_elements: int = 0  # see Deformation.inverted_elements
    averaged_min_det_f: float = 1.0  # see Deformation.averaged_min_det_f

    @property
    def contact_force_norm_n(self) -> float:
        """|contact_force_n|, 0 without contact."""
        return 0.0 if self.contact_force_n is None else float(np.linalg.norm(self.contact_force_n))

    @property
    def total_seconds(self) -> float:
        """Time of the frame's stages (their `imaging.*` sub-stages are inside `imaging`)."""
        return sum(v for k, v in self.stage_seconds.items() if "." not in k)


@dataclass(frozen=True)
class Deformation:
    pose: Pose
    projection: object  # backprojection.BackProjection
    effects: Effects
    contact: object | None  # mechanics.ContactResult, None when nothing deformed
    # reference points (and, optionally, their mechanics.PointLocation) -> displacement
    displacement_at: Callable[..., np.ndarray] | None
    max_displacement_m: float  # largest |u| near the view
    inflow_m: np.ndarray  # (2, 3) how far tissue moves into the view through each face (lower, upper ends)
    coupled: np.ndarray  # (n_elements,) bool: the elements that send and receive through tissue
    scatterers_probe_m: np.ndarray  # (N, 3) the echoing scatterers in view, moved, probe frame
    amplitudes: np.ndarray  # (N,)
    stage_seconds: dict[str, float] = field(default_factory=dict)
    # A linear solution strained beyond the scene's mechanics.linear_strain_limit: flagged, not hidden
    beyond_linear_limit: bool = False
    # More than MAX_FRICTIONLESS_SHARE of the contact nodes carried without friction: the drag (tangential
    # force, tissue carried along) is not trustworthy; flagged, not hidden
    friction_incomplete: bool = False

    @property
    def strain(self) -> float:
        """Largest principal strain averaged over 3 mm cubes under the contact (mesh-independent; 0.2 = 20 %)."""
        return 0.0 if self.contact is None else self.contact.strain

    @property
    def facet_penetration_m(self) -> float:
        """Deepest skin facet centroid inside the probe beyond its chord allowance: the linear contact holds
        the skin's nodes out of the probe, not the facets between them (0 for the neo-Hookean model, which
        holds both)."""
        return 0.0 if self.contact is None else self.contact.max_facet_penetration_m

    @property
    def inverted_elements(self) -> int:
        """Elements turned inside out (det F <= 0). The linear model is refused where its deformation averaged
        over 3 mm cubes folds the tissue over, not for these: how many a linear solution inverts under the
        probe's rounded corner depends on the mesh (contact.py); reported, not hidden. Always 0 for the
        neo-Hookean model, refused otherwise."""
        return 0 if self.contact is None else self.contact.inverted_elements

    @property
    def averaged_min_det_f(self) -> float:
        """The smallest det(I + grad u) of grad u averaged over 3 mm cubes under the contact (1 undeformed; a
        linear frame at or below 0 is refused: it folds the tissue over)."""
        return 1.0 if self.contact is None else self.contact.averaged_min_det_f


class Simulator:
    """One scene, many poses. Heavy state (JIT kernels, the FEM precompute) is built once, lazily."""

    def __init__(self, scene: Scene, preset: str | None = None):
        self.scene = scene
        self.preset = preset or scene.acquisition.preset
        if self.preset not in PRESETS:
            raise SceneError(f"preset: got {self.preset!r}, expected one of {PRESETS}")
        self._mechanics = None
        self._last_contact = None  # (pose, friction on, contact result) of the last deformed frame
        self._contact_history = None  # where the skin sticks to the probe, from the last deformed frame
        self._large_equilibrium = None  # the last neo-Hookean frame's solution: the next one starts there
        self._scatterer_cache: ScattererCache | None = None  # reference scatterers located in the mesh

    def forget_contact(self) -> None:
        """Start a new sequence: no friction history, no contact solution to reuse or start from."""
        self._last_contact = self._contact_history = self._large_equilibrium = None

    # -------------------------------------------------------------------------------------- set-up
    def prepare(self, deformation: bool = True) -> dict[str, float]:
        """Compile kernels and, unless the scene is rigid, build the FEM precompute now, so that no frame
        pays for them. Returns the seconds each took."""
        seconds = {"jit_warm_up": imaging.warm_up(self.scene.probe, self.scene.acquisition, self.preset)}
        start = time.perf_counter()
        fetch_box(self.scene, Pose(np.zeros(3), np.diag([1.0, -1.0, -1.0])), np.full(3, -1e-3), np.full(3, 1e-3))
        deformation_warm_up(self.scene)
        seconds["jit_scatterers"] = time.perf_counter() - start
        if not self.scene.skin.flat:  # a curved skin's ray search is compiled code too
            from .backprojection import back_project
            start = time.perf_counter()
            back_project(self.scene.probe, self.scene.skin, Pose(np.zeros(3), np.diag([1.0, -1.0, -1.0])))
            seconds["jit_skin"] = time.perf_counter() - start
        if deformation and self.scene.effects["deformation"] != "off":
            start = time.perf_counter()
            self.mechanics()
            seconds["fem_precompute"] = time.perf_counter() - start
            if self.scene.mechanics.model == "neo_hookean":  # its model, not frame 1's
                from .mechanics.large_contact import prepare_large_contact
                start = time.perf_counter()
                prepare_large_contact(self._mechanics, self.scene)
                seconds["neo_hookean_precompute"] = time.perf_counter() - start
        return seconds

    def mechanics(self):
        if self._mechanics is None:
            from .mechanics import assembly
            self._mechanics = assembly.precompute(self.scene)
        return self._mechanics

    # -------------------------------------------------------------------------------------- per pose
    def simulate(self, pose: Pose) -> Frame:
        return self.render(self.deform(pose))

    def deform(self, pose: Pose) -> "Deformation":
        """Stages B and C for one pose: back-projection, the contact solve if it touches, and the scatterers
        in view moved by it. `render` images them; a caller may run the two in separate threads (a pipeline
        of frames)."""
        from .backprojection import back_project
        check_pose_near_phantom(self.scene, pose)
        check_beam_into_tissue(pose)
        timer = _StageTimer()
        with timer("backprojection"):
            projection = back_project(self.scene.probe, self.scene.skin, pose)
        effects = resolve_effects(self.scene, projection.in_contact)
        if not effects.deformation:
            self._contact_history = None  # contact lost: the skin no longer sticks anywhere
            return self._with_scatterers(pose, projection, effects, None, None, 0.0, np.zeros((2, 3)), timer)
        if self._mechanics is None:
            with timer("fem_precompute"):
                self.mechanics()
        from .mechanics import ContactError, displacement_at, displacement_bounds_in_box
        mechanics = self._mechanics
        try:
            contact = self._contact(pose, projection, effects, timer)
            # Every frame passes the contact checks here, so nothing downstream sees a bad solution.
            contact.require_sound()
        except ContactError as e:
            raise PoseError(f"contact: {e}") from e
        lower, upper = field_of_view_box(self.scene)
        # Tissue that ends up in the view starts at most about as far away as the probe moved it.
        reach = projection.indentation_m + 2e-3
        field = contact.point_displacement_m
        max_displacement, inflow = displacement_bounds_in_box(mechanics, field, pose, lower, upper, reach)

        def displacement(points_m, location=None):
            return displacement_at(mechanics, field, points_m, location)

        return self._with_scatterers(pose, projection, effects, contact, displacement, max_displacement, inflow,
                                     timer)

    def _with_scatterers(self, pose, projection, effects, contact, displacement, max_displacement, inflow,
                         timer) -> "Deformation":
        """The deformation, with the elements it couples and the scatterers in view it moves."""
        scene = self.scene
        with timer("coupling"):
            coupled = coupled_elements(scene, pose, displacement)
        if not coupled.any():  # a probe in the air: no element sends sound into tissue, nothing echoes
            positions_probe, amplitudes = np.zeros((0, 3)), np.zeros(0)
        else:
            if effects.deformation:
                with timer("scatterers_deformed"):
                    scatterers = deformed_field_of_view(scene, pose, displacement, inflow,
                                                        expand=effects.fov_expansion,
                                                        cache=self._scatterers_located()).scatterers
            else:
                with timer("scatterers"):
                    scatterers = fetch_field_of_view(scene, pose)
            echoing = scatterers.amplitudes != 0  # anechoic scatterers cost imaging time and add nothing
            positions_probe = pose.to_probe(scatterers.positions_m[echoing])
            amplitudes = scatterers.amplitudes[echoing]
        friction_incomplete = (contact is not None and
                               contact.frictionless_nodes > MAX_FRICTIONLESS_SHARE * int(contact.active.sum()))
        beyond_linear_limit = (contact is not None and not contact.large_strain
                               and contact.strain > scene.mechanics.linear_strain_limit)
        return Deformation(pose, projection, effects, contact, displacement, max_displacement, inflow, coupled,
                           positions_probe, amplitudes, timer.seconds, beyond_linear_limit, friction_incomplete)

    def render(self, deformation: "Deformation") -> Frame:
        """Stage D: the deformation's scatterers imaged: the frame of `deformation.pose`."""
        timer = _StageTimer()
        timer.seconds.update(deformation.stage_seconds)
        scene, probe, pose = self.scene, self.scene.probe, deformation.pose
        effects, contact = deformation.effects, deformation.contact
        positions_probe, amplitudes = deformation.scatterers_probe_m, deformation.amplitudes
        try:
            with timer("imaging"):
                image = imaging.simulate_image(positions_probe, amplitudes, probe, scene.acquisition, self.preset,
                                               elevation=effects.elevation, attenuation=effects.attenuation,
                                               compounding=effects.compounding,
                                               coupled_elements=deformation.coupled)
        except imaging.ImagingError as e:  # a non-finite image is refused, never shown black
            raise PoseError(f"imaging: {e}") from e
        stage_seconds = dict(timer.seconds)
        for name, seconds in image.stage_seconds.items():
            stage_seconds[f"imaging.{name}"] = seconds
        projection = deformation.projection
        return Frame(
            bmode=image.bmode, envelope=image.envelope, x_m=image.x_m, z_m=image.z_m,
            angles_rad=image.angles_rad, fs_hz=image.fs_hz,
            stages=tuple(timer.seconds), stage_seconds=stage_seconds,
            indentation_m=float(projection.indentation_m) if projection.in_contact else 0.0,
            contact_force_n=None if contact is None else np.asarray(contact.contact_force_n, dtype=float),
            contact_torque_n_m=None if contact is None else contact.torque_about(pose.position_m),
            contact_area_m2=0.0 if contact is None else float(contact.contact_area_m2),
            max_displacement_m=deformation.max_displacement_m,
            scatterers_probe_m=positions_probe, amplitudes=amplitudes, pose=pose,
            reference_pose=projection.reference_pose, effects=effects,
            displacement_at=deformation.displacement_at, strain=deformation.strain,
            beyond_linear_limit=deformation.beyond_linear_limit,
            friction_incomplete=deformation.friction_incomplete,
            facet_penetration_m=deformation.facet_penetration_m, inverted_elements=deformation.inverted_elements,
            averaged_min_det_f=deformation.averaged_min_det_f)

    def _scatterers_located(self) -> ScattererCache:
        if self._scatterer_cache is None:
            from .mechanics import locate_points
            mechanics = self.mechanics()
            self._scatterer_cache = ScattererCache(self.scene, lambda points_m: locate_points(mechanics, points_m))
        return self._scatterer_cache

    def _contact(self, pose: Pose, projection, effects: Effects, timer: "_StageTimer"):
        from .mechanics import contact as contact_mechanics
        last = self._last_contact
        if last is not None and last[0].same_as(pose) and last[1] == effects.friction:
            timer.seconds["contact_reused"] = 0.0
            return last[2]
        # `auto` runs the linear model and flags a frame beyond its strain limit (see `deform`): a neo-Hookean
        # frame costs 5-250 s on the default mesh, too slow to stand in for a refused or strained linear one
        # in a live stream.
        if self.scene.mechanics.model == "neo_hookean":
            from .mechanics.large_contact import solve_large_contact
            # Frictionless (its stages list no `friction`), warm-started from the previous such frame.
            contact, self._large_equilibrium = solve_large_contact(self._mechanics, self.scene, pose, projection,
                                                                   self._large_equilibrium)
        else:
            contact = contact_mechanics.solve_contact(self._mechanics, self.scene.probe, pose, projection,
                                                      self.scene.friction if effects.friction else None,
                                                      self._contact_history)
        # The solve times its own steps: contact_prepare (a new tile), contact, friction, displacement_field.
        timer.seconds.update(contact.stage_seconds)
        if not contact.problems:  # a refused frame leaves the sequence's state as it was
            self._last_contact = (pose, effects.friction, contact)
            self._contact_history = contact.history
        return contact


def check_beam_into_tissue(pose: Pose, max_tilt_deg: float = MAX_BEAM_TILT_DEG) -> None:
    """A beam pointing up, sideways or nearly along the skin images no tissue: a wrong orientation (the
    identity quaternion points the beam up), not a scan. Refused wherever a pose enters."""
    tilt_deg = float(np.degrees(np.arccos(np.clip(-pose.rotation[2, 2], -1.0, 1.0))))
    if not tilt_deg <= max_tilt_deg:
        raise PoseError(f"pose.orientation: the beam points {tilt_deg:.1f} deg from straight down (-z); "
                        f"expected at most {max_tilt_deg:g} deg, into the tissue (an untilted probe is "
                        "qw qx qy qz = 0 1 0 0; the identity 1 0 0 0 points the beam up)")


def check_pose_near_phantom(scene: Scene, pose: Pose, max_distance_m: float = MAX_DISTANCE_FROM_PHANTOM_M) -> None:
    """A probe face far from the phantom is a tracker glitch or a wrong frame, not a scan: reject it."""
    with np.errstate(over="ignore", invalid="ignore"):  # a position near the float maximum: inf, rejected
        nearest = np.clip(pose.position_m, scene.box.lower_m, scene.box.upper_m)
        distance = float(np.linalg.norm(pose.position_m - nearest))
        position_mm = [float(f"{v:.6g}") for v in pose.position_m * 1e3]
    if not distance <= max_distance_m:
        raise PoseError(f"pose.position: got {position_mm} mm, {distance * 1e3:.4g} mm from the phantom; "
                        f"expected within {max_distance_m * 1e3:g} mm of it (wrong frame or tracker glitch?)")


class _StageTimer:
    def __init__(self):
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start
