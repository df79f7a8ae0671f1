"""The scene model: frozen SI dataclasses of geometry, materials, probe, acquisition, friction, effects, seed.

`loader.py` builds them from a scene file; the inclusion kinds (`inclusions.py`, `surface_mesh.py`,
`label_volume.py`) each know their own tissue lookup, mesher geometry, volume and marker outlines.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .inclusions import Inclusion
    from .label_volume import LabelVolume

MM = 1e-3
KPA = 1e3
MHZ = 1e6
MECHANICS_MODELS = ("auto", "linear", "neo_hookean")
EFFECT_NAMES = ("deformation", "friction", "fov_expansion", "elevation", "attenuation", "compounding")
EFFECT_VALUES = ("auto", "on", "off")
PRESETS = ("reference", "fast", "preview")
MESH_LEVELS = ("coarse", "default", "fine")


class SceneError(ValueError):
    """A scene file, or an override of it, is invalid. The message names file, key path, value and what
    was expected."""


# --------------------------------------------------------------------------------------------- dataclasses
@dataclass(frozen=True)
class Material:
    name: str
    youngs_modulus_pa: float  # 0 for a void
    poisson_ratio: float
    echogenicity: float  # scatterer amplitude scale, 0 = anechoic
    void: bool = False  # not meshed: a fluid-filled or empty cavity with no stiffness
    # Sound does not pass it (bone: it reflects nearly all of it): tissue beyond it along the beam is silent.
    shadowing: bool = False
    scatterer_density_per_m3: float | None = None  # None: the scene's `scatterers.density_per_mm3`


@dataclass(frozen=True)
class Box:
    """The phantom: x in [-size_x/2, size_x/2], y likewise, z in [-depth, 0] (top surface at z = 0)."""
    size_x_m: float
    size_y_m: float
    depth_m: float

    @property
    def lower_m(self) -> np.ndarray:
        return np.array([-self.size_x_m / 2, -self.size_y_m / 2, -self.depth_m])

    @property
    def upper_m(self) -> np.ndarray:
        return np.array([self.size_x_m / 2, self.size_y_m / 2, 0.0])

    def contains(self, points_m: np.ndarray) -> np.ndarray:
        p = np.asarray(points_m)
        return np.all((p >= self.lower_m) & (p <= self.upper_m), axis=-1)

    # The box is also the flat skin of a scene without a label volume: the same interface as
    # `label_volume.HeightFieldSkin` (back-projection, contact and coupling ask the scene's `skin`).
    flat = True  # back-projection has a closed form for it
    sample_depth_m = 0.0  # the mesh's top is exactly this surface: fields can be sampled on it
    def height_at(self, xy_m: np.ndarray) -> np.ndarray:
        """z (m) of the undeformed skin over phantom (x, y) (..., 2): 0 on the top face, NaN beside it."""
        xy = np.asarray(xy_m, dtype=float)
        on_top = (np.abs(xy[..., 0]) <= self.size_x_m / 2) & (np.abs(xy[..., 1]) <= self.size_y_m / 2)
        return np.where(on_top, 0.0, np.nan)

    def normal_at(self, xy_m: np.ndarray) -> np.ndarray:
        """Outward unit normal (..., 3) of the skin over (x, y)."""
        return np.broadcast_to(np.array([0.0, 0.0, 1.0]), (*np.shape(xy_m)[:-1], 3)).copy()

    def beam_depth(self, origins_m: np.ndarray, beam: np.ndarray) -> np.ndarray:
        """Distance t (m) along the unit `beam` (pointing down) from each origin (N x 3) to where it meets
        the skin (negative: the origin is below it); NaN where the beam line misses the skin."""
        o = np.asarray(origins_m, dtype=float).reshape(-1, 3)
        t = -o[:, 2] / beam[2]
        hit = o[:, :2] + t[:, None] * beam[:2]
        return np.where(np.isfinite(self.height_at(hit)), t, np.nan)

    def on_skin(self, points_m: np.ndarray, tolerance_m: float = 1e-9) -> np.ndarray:
        p = np.asarray(points_m, dtype=float)
        return np.abs(p[..., 2] - self.height_at(p[..., :2])) <= tolerance_m


@dataclass(frozen=True)
class Probe:
    name: str
    n_elements: int
    pitch_m: float
    element_width_m: float
    center_frequency_hz: float
    fractional_bandwidth: float  # -6 dB two-way, as a fraction of fc
    element_height_m: float  # elevation aperture
    elevation_focus_m: float
    face_length_m: float  # along the array (probe x)
    face_width_m: float  # elevation (probe y)
    fillet_radius_m: float
    body_height_m: float  # how far the rigid body extends up from the face (probe -z)
    imaging_depth_m: float

    @property
    def element_x_m(self) -> np.ndarray:
        """Element centres along probe x, symmetric about the face centre."""
        return (np.arange(self.n_elements) - (self.n_elements - 1) / 2) * self.pitch_m


@dataclass(frozen=True)
class Acquisition:
    n_plane_waves: int
    steering_min_rad: float
    steering_max_rad: float
    dynamic_range_db: float
    crop_x_m: tuple[float, float]  # lateral, probe frame
    crop_z_m: tuple[float, float]  # depth from the probe face
    pixel_size_m: float
    speed_of_sound_m_s: float
    sampling_factor: float  # fs = sampling_factor * fc
    attenuation_db_cm_mhz: float
    receive_f_number: float
    elevation_slab_m: float  # full elevation thickness of scatterers the imaging uses
    preset: str
    gain_db: float = 0.0  # display gain over the calibrated reference level
    tgc_depths_m: tuple[float, ...] = (0.0,)  # time-gain compensation: depths (increasing) ...
    tgc_gains_db: tuple[float, ...] = (0.0,)  # ... and the gain there, linear in between, constant beyond
    normalize_per_frame: bool = False  # display each frame against its own brightest pixel instead

    @property
    def steering_angles_rad(self) -> np.ndarray:
        if self.n_plane_waves == 1:
            return np.array([(self.steering_min_rad + self.steering_max_rad) / 2])
        return np.linspace(self.steering_min_rad, self.steering_max_rad, self.n_plane_waves)

    @property
    def x_m(self) -> np.ndarray:
        """Pixel-centre lateral positions (image columns), smallest x first."""
        return _pixel_centres(self.crop_x_m, self.pixel_size_m)

    @property
    def z_m(self) -> np.ndarray:
        """Pixel-centre depths (image rows), row 0 nearest the probe face."""
        return _pixel_centres(self.crop_z_m, self.pixel_size_m)


@dataclass(frozen=True)
class Friction:
    """Adams adhesion friction: tangential traction tau = tau0 + alpha * p, with memory of where the skin
    stuck to the probe; a pose jump beyond `history_reset_m` between frames forgets it."""
    tau0_pa: float
    alpha: float
    history_reset_m: float = 5e-3

    @property
    def frictionless(self) -> bool:
        return self.tau0_pa == 0.0 and self.alpha == 0.0


@dataclass(frozen=True)
class Scatterers:
    density_per_m3: float
    cell_size_m: float


@dataclass(frozen=True)
class MeshSettings:
    level: str  # coarse | default | fine
    element_order: int  # 1 or 2; 2 for near-incompressible tissue
    # Elements across a thin wall (a vessel's), 0: the level's sizes only. No default here: the loader's
    # depends on the order and level (2 for linear tetrahedra at the default and fine levels, which bend too
    # stiffly with one; 0 for quadratic ones and the coarse level).
    elements_across_wall: int
    # Linear tetrahedra share their volume change over patches of this many (`mechanics/volume_patches.py`),
    # so nearly incompressible tissue does not lock them; 1: each its own (plain P1). No default here either:
    # the loader's is 4 for linear tetrahedra at the default and fine levels, 1 at the coarse level and for
    # quadratic ones.
    elements_per_volume_patch: int


@dataclass(frozen=True)
class MechanicsModel:
    """Which constitutive model the contact is solved with: `linear` (small strain), `neo_hookean` (large
    strain), or `auto`: the linear one, a frame strained beyond `linear_strain_limit` flagged (README, "Large
    deformation": a neo-Hookean frame is too slow to stand in for it)."""
    model: str = "auto"
    linear_strain_limit: float = 0.2  # dimensionless (0.2 = 20 % strain)


@dataclass(frozen=True)
class Coupling:
    """How the probe couples sound into the tissue: an element sends and receives only where the tissue
    surface lies within the gel layer's thickness of the face (0: only where they touch)."""
    gel_thickness_m: float = 1e-3


@dataclass(frozen=True)
class Transform:
    """Rigid transform tracker -> phantom: p_phantom = R p_tracker + t."""
    translation_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Scene:
    name: str
    source: str  # the scene file's path, or "<dict>"
    box: Box
    background: str  # material name of the box ("" with a label volume: the body is the volume's)
    materials: tuple[Material, ...]  # label i <-> materials[i]
    inclusions: "tuple[Inclusion, ...]"  # painted in file order over the body
    probe: Probe
    acquisition: Acquisition
    friction: Friction
    scatterers: Scatterers
    mesh: MeshSettings
    effects: dict = field(hash=False)  # effect name -> auto | on | off
    tracker_to_phantom: Transform = Transform()
    coupling: Coupling = Coupling()
    mechanics: MechanicsModel = MechanicsModel()
    seed: int = 0
    # What `deformus demo` runs on this scene instead of the paper's sec. 3.2 sequence (absolute path)
    demo_trajectory: str | None = None
    resolved: str = field(default="", repr=False)  # canonical JSON of the resolved scene (for hashing)
    # The body from a segmentation (its tissue, its curved skin); None: the box of `background` tissue.
    label_volume: "LabelVolume | None" = field(default=None, repr=False, compare=False)

    @property
    def skin(self):
        """The undeformed tissue surface the probe meets: the box's flat top, or the label volume's skin."""
        return self.box if self.label_volume is None else self.label_volume.skin

    @property
    def content_hash(self) -> str:
        return hashlib.sha256(self.resolved.encode()).hexdigest()[:16]

    def section_hash(self, *sections: str) -> str:
        """Hash of some top-level sections only (e.g. the mesh cache depends on geometry, not on imaging)."""
        raw = json.loads(self.resolved)
        return hashlib.sha256(json.dumps({s: raw.get(s) for s in sections}, sort_keys=True).encode()
                              ).hexdigest()[:16]

    def label_of(self, material_name: str) -> int:
        return [m.name for m in self.materials].index(material_name)

    @property
    def echogenicity_by_label(self) -> np.ndarray:
        return np.array([m.echogenicity for m in self.materials])

    @property
    def scatterer_density_by_label(self) -> np.ndarray:
        """Scatterers per m^3 in each material (its own density, or the scene's)."""
        return np.array([self.scatterers.density_per_m3 if m.scatterer_density_per_m3 is None
                         else m.scatterer_density_per_m3 for m in self.materials])


def _pixel_centres(span: tuple[float, float], step: float) -> np.ndarray:
    n = max(1, int(round((span[1] - span[0]) / step)))
    return span[0] + (np.arange(n) + 0.5) * (span[1] - span[0]) / n


def tissue_labels(scene: Scene, points_m: np.ndarray) -> np.ndarray:
    """Label (index into scene.materials) of the tissue at each point (N x 3, phantom frame, metres).

    The body (the box of background tissue, or the label volume) is painted first, then the inclusions in
    file order, so a later inclusion overrides an earlier one where they overlap. Points outside the body
    (outside the box, or in air) get -1, and inclusions do not paint there.
    """
    p = np.ascontiguousarray(np.asarray(points_m, dtype=float).reshape(-1, 3))
    if scene.label_volume is not None:
        labels = scene.label_volume.labels_at(p)
    else:
        labels = np.where(scene.box.contains(p), scene.label_of(scene.background), -1).astype(np.int32)
    for inclusion in scene.inclusions:
        inclusion.paint(p, labels, scene.label_of)
    return labels
