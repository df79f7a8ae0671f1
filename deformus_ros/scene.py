"""Stage A input: the scene file (geometry, materials, probe, acquisition, friction, effects, seed).

Scene files are YAML in mm / kPa / MHz / degrees with the unit in every key name; everything is converted
to SI once, here, into frozen dataclasses. Validation errors name the file, the key path, the value and what
was expected, so a user can fix a scene without reading this code.
"""
from __future__ import annotations

import copy
import hashlib
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numba
import numpy as np
import yaml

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


@dataclass(frozen=True)
class Inclusion:
    """One inclusion. `kind` is hollow_cylinder, cylinder, sphere, ellipsoid or layer.

    Cylinders: `center_m` on the axis, unit `axis`, `length_m` (inf: through the whole box).
    hollow_cylinder: `inner_radius_m` < `outer_radius_m`; `tissue` is the wall, `inner_tissue` the lumen.
    sphere: `outer_radius_m`. ellipsoid: `semi_axes_m` along the phantom axes. layer: z in
    [`bottom_z_m`, `top_z_m`].
    """
    kind: str
    name: str
    tissue: str
    center_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axis: tuple[float, float, float] = (0.0, 1.0, 0.0)
    length_m: float = math.inf
    outer_radius_m: float = 0.0
    inner_radius_m: float = 0.0
    inner_tissue: str = ""
    semi_axes_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    top_z_m: float = 0.0
    bottom_z_m: float = 0.0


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


@dataclass(frozen=True)
class MechanicsModel:
    """Which constitutive model the contact is solved with: `linear` (small strain), `neo_hookean` (large
    strain), or `auto`: linear while the largest strain of a frame stays below `linear_strain_limit`."""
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
    background: str  # material name of the box
    materials: tuple[Material, ...]  # label i <-> materials[i]
    inclusions: tuple[Inclusion, ...]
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
    resolved: str = field(default="", repr=False)  # canonical JSON of the resolved scene (for hashing)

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


def _pixel_centres(span: tuple[float, float], step: float) -> np.ndarray:
    n = max(1, int(round((span[1] - span[0]) / step)))
    return span[0] + (np.arange(n) + 0.5) * (span[1] - span[0]) / n


# --------------------------------------------------------------------------------------------- labels
_KIND_CODES = {"cylinder": 0, "hollow_cylinder": 1, "sphere": 2, "ellipsoid": 3, "layer": 4}


def tissue_labels(scene: Scene, points_m: np.ndarray) -> np.ndarray:
    """Label (index into scene.materials) of the tissue at each point (N x 3, phantom frame, metres).

    Inclusions are painted in file order over the background, so a later inclusion overrides an earlier
    one where they overlap. Points outside the box get -1.
    """
    p = np.ascontiguousarray(np.asarray(points_m, dtype=float).reshape(-1, 3))
    return _labels_kernel(p, _inclusion_table(scene), scene.label_of(scene.background),
                          scene.box.lower_m, scene.box.upper_m)


def _inclusion_table(scene: Scene) -> np.ndarray:
    """One row per inclusion: kind, centre, axis, half length, radii, semi-axes, layer z range, labels."""
    rows = []
    for inc in scene.inclusions:
        rows.append([_KIND_CODES[inc.kind], *inc.center_m, *inc.axis, inc.length_m / 2, inc.outer_radius_m,
                     inc.inner_radius_m, *(inc.semi_axes_m if inc.kind == "ellipsoid" else (1.0, 1.0, 1.0)),
                     inc.top_z_m, inc.bottom_z_m, scene.label_of(inc.tissue),
                     scene.label_of(inc.inner_tissue) if inc.inner_tissue else -1])
    return np.array(rows, dtype=float).reshape(-1, 17)


@numba.njit(cache=True, parallel=True)
def _labels_kernel(points, table, background, box_lower, box_upper):
    labels = np.empty(len(points), dtype=np.int32)
    for n in numba.prange(len(points)):
        x, y, z = points[n, 0], points[n, 1], points[n, 2]
        if (x < box_lower[0] or x > box_upper[0] or y < box_lower[1] or y > box_upper[1]
                or z < box_lower[2] or z > box_upper[2]):
            labels[n] = -1
            continue
        label = background
        for row in table:
            kind = int(row[0])
            dx, dy, dz = x - row[1], y - row[2], z - row[3]
            if kind <= 1:
                along = dx * row[4] + dy * row[5] + dz * row[6]
                rx, ry, rz = dx - along * row[4], dy - along * row[5], dz - along * row[6]
                radial2 = rx * rx + ry * ry + rz * rz
                if abs(along) <= row[7] and radial2 < row[8] * row[8]:
                    label = int(row[15])
                    if kind == 1 and radial2 < row[9] * row[9]:
                        label = int(row[16])
            elif kind == 2:
                if dx * dx + dy * dy + dz * dz < row[8] * row[8]:
                    label = int(row[15])
            elif kind == 3:
                if (dx / row[10]) ** 2 + (dy / row[11]) ** 2 + (dz / row[12]) ** 2 < 1.0:
                    label = int(row[15])
            elif row[14] <= z <= row[13]:
                label = int(row[15])
        labels[n] = label
    return labels


# --------------------------------------------------------------------------------------------- loading
def load_scene(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Scene:
    """Load, resolve (probe file relative to the scene file), apply `key.path=value` overrides, validate."""
    path = Path(path)
    raw = _read_yaml(path)
    if isinstance(raw, dict) and isinstance(raw.get("probe"), str):
        probe_path = (path.parent / raw["probe"]).resolve()
        if not probe_path.is_file():
            raise SceneError(f"{path}: probe: file {raw['probe']!r} not found (looked for {probe_path})")
        raw["probe"] = _read_yaml(probe_path)
    for item in overrides:
        apply_override(raw, item, str(path))
    return scene_from_dict(raw, str(path))


def _read_yaml(path: Path) -> Any:
    try:
        with open(path) as f:
            return load_yaml(f)
    except FileNotFoundError:
        raise SceneError(f"{path}: file not found") from None
    except yaml.YAMLError as e:
        raise SceneError(f"{path}: not valid YAML: {e}") from None


class _Yaml12Loader(yaml.SafeLoader):
    """PyYAML follows YAML 1.1, which reads `1e6` or `2E-3` (no dot) as strings; scene files and `--set`
    values follow YAML 1.2's core schema, where they are numbers."""


_Yaml12Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?$|^[-+]?\.(inf|Inf|INF)$|^\.(nan|NaN|NAN)$"),
    list("-+0123456789."))


def load_yaml(text_or_stream) -> Any:
    return yaml.load(text_or_stream, Loader=_Yaml12Loader)


def apply_override(raw: dict, item: str, source: str = "<override>") -> None:
    """Apply one `a.b.c=value` override in place; the value is parsed as YAML (numbers, lists, strings)."""
    if "=" not in item:
        raise SceneError(f"{source}: override {item!r}: expected key.path=value")
    key, text = item.split("=", 1)
    parts = key.strip().split(".")
    try:
        value = load_yaml(text)
    except yaml.YAMLError:
        value = text
    node = raw
    for i, part in enumerate(parts[:-1]):
        here = ".".join(parts[: i + 1])
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise SceneError(f"{source}: override {key}: {here} is not an index of a list of {len(node)}")
            node = node[int(part)]
        elif isinstance(node, dict):
            # A section the file leaves out (all defaults) is created; an unknown one is reported by validation.
            node = node.setdefault(part, {})
        else:
            raise SceneError(f"{source}: override {key}: {here} is not a section")
    last = parts[-1]
    if isinstance(node, list):
        if not last.isdigit() or int(last) >= len(node):
            raise SceneError(f"{source}: override {key}: {last!r} is not an index of a list of {len(node)}")
        node[int(last)] = value
    elif isinstance(node, dict):
        node[last] = value  # an unknown key is reported by validation, with the expected keys
    else:
        raise SceneError(f"{source}: override {key}: parent is not a section")


class _Reader:
    """Takes typed, checked values out of one mapping and reports anything left over as unknown."""

    def __init__(self, data: Any, where: str, source: str):
        self.source, self.where = source, where
        if not isinstance(data, dict):
            self.fail(where, data, "a mapping")
        self.data, self.used = data, set()

    def fail(self, key: str, value: Any, expected: str):
        raise SceneError(f"{self.source}: {key}: got {value!r}, expected {expected}")

    def path(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def get(self, key: str, kind: str, default: Any = ..., check: Callable[[Any], bool] | None = None,
            expected: str = "") -> Any:
        self.used.add(key)
        if key not in self.data:
            if default is ...:
                raise SceneError(f"{self.source}: {self.path(key)}: missing required key"
                                 + (f" ({expected})" if expected else ""))
            return default
        value = self.data[key]
        value = self._convert(key, value, kind)
        if check is not None and not check(value):
            self.fail(self.path(key), self.data[key], expected or "a valid value")
        return value

    def _convert(self, key: str, value: Any, kind: str) -> Any:
        where = self.path(key)
        if kind == "float":
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                self.fail(where, value, "a finite number")
            return float(value)
        if kind == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                self.fail(where, value, "an integer")
            return int(value)
        if kind == "str":
            if not isinstance(value, str):
                self.fail(where, value, "a string")
            return value
        if kind == "bool":
            if not isinstance(value, bool):
                self.fail(where, value, "true or false")
            return value
        if kind.startswith("vec"):
            n = int(kind[3:])
            if (not isinstance(value, (list, tuple)) or len(value) != n
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                               for v in value)):
                self.fail(where, value, f"a list of {n} finite numbers")
            return tuple(float(v) for v in value)
        if kind == "section":
            return value
        raise AssertionError(kind)

    def done(self, known_extra: tuple[str, ...] = ()):
        unknown = sorted(set(self.data) - self.used - set(known_extra))
        if unknown:
            raise SceneError(f"{self.source}: {self.path(unknown[0])}: unknown key (value "
                             f"{self.data[unknown[0]]!r}); known keys here: {', '.join(sorted(self.used))}")


def _positive(v):
    return v > 0


def scene_from_dict(raw: dict, source: str = "<dict>") -> Scene:
    """Validate a resolved scene mapping (probe already inlined) and convert it to SI dataclasses."""
    raw = copy.deepcopy(raw)
    top = _Reader(raw, "", source)
    name = top.get("name", "str", "scene")
    seed = top.get("seed", "int", 0, lambda v: 0 <= v < 2**63, "an integer in [0, 2^63)")

    materials = _read_materials(top.get("materials", "section"), source)
    material_names = [m.name for m in materials]

    def tissue_name(reader: _Reader, key: str) -> str:
        return reader.get(key, "str", check=lambda v: v in material_names,
                          expected=f"one of the materials {material_names}")

    ph = _Reader(top.get("phantom", "section"), "phantom", source)
    box = Box(ph.get("size_x_mm", "float", check=_positive, expected="> 0 mm") * MM,
              ph.get("size_y_mm", "float", check=_positive, expected="> 0 mm") * MM,
              ph.get("depth_mm", "float", check=_positive, expected="> 0 mm") * MM)
    background = tissue_name(ph, "tissue")
    ph.done()
    if next(m for m in materials if m.name == background).void:
        raise SceneError(f"{source}: phantom.tissue: got {background!r}, expected a solid (non-void) material")

    inclusions_raw = top.get("inclusions", "section", [])
    if not isinstance(inclusions_raw, list):
        top.fail("inclusions", inclusions_raw, "a list of inclusions")
    inclusions = tuple(_read_inclusion(item, f"inclusions.{i}", source, box, tissue_name)
                       for i, item in enumerate(inclusions_raw))

    probe = _read_probe(top.get("probe", "section", expected="a probe file path or mapping"), source)
    acquisition = _read_acquisition(top.get("acquisition", "section", {}), source, probe)

    fr = _Reader(top.get("friction", "section", {}), "friction", source)
    friction = Friction(fr.get("tau0_kPa", "float", 0.0, lambda v: v >= 0, ">= 0 kPa") * KPA,
                        fr.get("alpha", "float", 0.0, lambda v: v >= 0, ">= 0 (dimensionless)"),
                        fr.get("history_reset_mm", "float", 5.0, _positive, "> 0 mm") * MM)
    fr.done()

    sc = _Reader(top.get("scatterers", "section", {}), "scatterers", source)
    scatterers = Scatterers(
        sc.get("density_per_mm3", "float", 20.0, _positive, "> 0 scatterers per mm^3") / MM**3,
        sc.get("cell_size_mm", "float", 1.0, lambda v: 0.05 <= v <= 20, "a cell size in [0.05, 20] mm") * MM)
    sc.done()

    me = _Reader(top.get("mesh", "section", {}), "mesh", source)
    for retired in ("reach_x_mm", "reach_y_mm"):
        if retired in me.data:
            raise SceneError(f"{source}: mesh.{retired}: no longer a setting; contact is solved wherever the "
                             "probe touches the top surface and the whole top is refined: remove the key")
    stiffest_nu = max((m.poisson_ratio for m in materials if not m.void), default=0.0)
    mesh = MeshSettings(
        me.get("level", "str", "default", lambda v: v in MESH_LEVELS, f"one of {MESH_LEVELS}"),
        me.get("element_order", "int", 2 if stiffest_nu >= 0.49 else 1, lambda v: v in (1, 2), "1 or 2"))
    me.done()
    if mesh.element_order == 1 and stiffest_nu >= 0.49:
        raise SceneError(f"{source}: mesh.element_order: got 1 with Poisson ratio {stiffest_nu}, expected 2: "
                         "linear tetrahedra lock for nu >= 0.49")

    ef = _Reader(top.get("effects", "section", {}), "effects", source)
    # YAML 1.1 reads a bare on/off as true/false; both spellings mean the same here.
    for e in EFFECT_NAMES:
        if isinstance(ef.data.get(e), bool):
            ef.data[e] = "on" if ef.data[e] else "off"
    effects = {e: ef.get(e, "str", "auto", lambda v: v in EFFECT_VALUES, f"one of {EFFECT_VALUES}")
               for e in EFFECT_NAMES}
    ef.done()

    tr = _Reader(top.get("tracker_to_phantom", "section", {}), "tracker_to_phantom", source)
    q = tr.get("rotation_wxyz", "vec4", (1.0, 0.0, 0.0, 0.0))
    if abs(math.sqrt(sum(v * v for v in q)) - 1.0) > 1e-3:
        tr.fail("tracker_to_phantom.rotation_wxyz", list(q), "a unit quaternion (w, x, y, z)")
    tracker = Transform(tuple(v * MM for v in tr.get("translation_mm", "vec3", (0.0, 0.0, 0.0))),
                        tuple(v / math.sqrt(sum(w * w for w in q)) for v in q))
    tr.done()

    co = _Reader(top.get("coupling", "section", {}), "coupling", source)
    coupling = Coupling(co.get("gel_thickness_mm", "float", Coupling.gel_thickness_m / MM,
                               lambda v: 0.0 <= v <= 20.0, "a gel layer thickness in [0, 20] mm") * MM)
    co.done()

    mo = _Reader(top.get("mechanics", "section", {}), "mechanics", source)
    mechanics = MechanicsModel(
        mo.get("model", "str", MechanicsModel.model, lambda v: v in MECHANICS_MODELS, f"one of {MECHANICS_MODELS}"),
        mo.get("linear_strain_limit", "float", MechanicsModel.linear_strain_limit, lambda v: 0.0 < v <= 1.0,
               "a strain in (0, 1]"))
    mo.done()
    top.done()

    return Scene(name=name, source=source, box=box, background=background, materials=materials,
                 inclusions=inclusions, probe=probe, acquisition=acquisition, friction=friction,
                 scatterers=scatterers, mesh=mesh, effects=effects, tracker_to_phantom=tracker, coupling=coupling,
                 mechanics=mechanics, seed=seed,
                 resolved=json.dumps(raw, sort_keys=True, default=str))


def _read_materials(data: Any, source: str) -> tuple[Material, ...]:
    if not isinstance(data, dict) or not data:
        raise SceneError(f"{source}: materials: got {data!r}, expected a mapping of material name to properties")
    out = []
    for name, props in data.items():
        r = _Reader(props, f"materials.{name}", source)
        void = r.get("void", "bool", False)
        if void:
            e_pa = r.get("youngs_modulus_kPa", "float", 0.0, lambda v: v == 0, "0 (or absent) for a void") * KPA
            nu = r.get("poisson_ratio", "float", 0.0, lambda v: -1 < v < 0.5, "in (-1, 0.5)")
        else:
            e_pa = r.get("youngs_modulus_kPa", "float", check=_positive, expected="> 0 kPa") * KPA
            nu = r.get("poisson_ratio", "float", check=lambda v: -1 < v < 0.5,
                       expected="a Poisson ratio in (-1, 0.5); 0.5 is incompressible and cannot be solved")
        echo = r.get("echogenicity", "float", 1.0, lambda v: v >= 0, ">= 0 (0 = anechoic)")
        r.done()
        out.append(Material(str(name), e_pa, nu, echo, void))
    return tuple(out)


def _read_inclusion(data: Any, where: str, source: str, box: Box, tissue_name) -> Inclusion:
    r = _Reader(data, where, source)
    kinds = ("hollow_cylinder", "cylinder", "sphere", "ellipsoid", "layer")
    kind = r.get("type", "str", check=lambda v: v in kinds, expected=f"one of {kinds}")
    name = r.get("name", "str", f"{kind}_{where.split('.')[-1]}")
    tissue = tissue_name(r, "tissue")
    fields: dict[str, Any] = {}
    if kind == "layer":
        top = r.get("top_z_mm", "float", check=lambda v: -box.depth_m / MM <= v <= 0,
                    expected=f"in [{-box.depth_m / MM:g}, 0] mm") * MM
        bottom = r.get("bottom_z_mm", "float", check=lambda v: -box.depth_m / MM <= v < top / MM,
                       expected=f"in [{-box.depth_m / MM:g}, top_z_mm) mm") * MM
        fields.update(top_z_m=top, bottom_z_m=bottom)
    else:
        center = np.array(r.get("center_mm", "vec3")) * MM
        if not (np.all(center > box.lower_m) and np.all(center < box.upper_m)):
            r.fail(f"{where}.center_mm", [float(v) for v in center / MM], "a point inside the phantom box "
                   f"x, y in (+-{box.size_x_m / 2 / MM:g}, +-{box.size_y_m / 2 / MM:g}) mm, "
                   f"z in ({-box.depth_m / MM:g}, 0) mm")
        fields["center_m"] = tuple(center)
        if kind in ("cylinder", "hollow_cylinder"):
            axis = np.array(r.get("axis", "vec3", (0.0, 1.0, 0.0)))
            if np.linalg.norm(axis) == 0:
                r.fail(f"{where}.axis", list(axis), "a non-zero direction")
            fields["axis"] = tuple(axis / np.linalg.norm(axis))
            fields["length_m"] = r.get("length_mm", "float", math.inf, _positive, "> 0 mm") * MM
            outer = r.get("outer_diameter_mm", "float", check=_positive, expected="> 0 mm") * MM / 2
            fields["outer_radius_m"] = outer
            if kind == "hollow_cylinder":
                inner = r.get("inner_diameter_mm", "float", check=_positive,
                              expected="> 0 mm and < outer_diameter_mm") * MM / 2
                if inner >= outer:
                    r.fail(f"{where}.inner_diameter_mm", inner * 2 / MM,
                           f"less than outer_diameter_mm ({outer * 2 / MM:g})")
                fields["inner_radius_m"] = inner
                fields["inner_tissue"] = tissue_name(r, "lumen_tissue")
            _check_cross_section_inside(r, where, center, np.asarray(fields["axis"]), outer, box)
        elif kind == "sphere":
            radius = r.get("diameter_mm", "float", check=_positive, expected="> 0 mm") * MM / 2
            fields["outer_radius_m"] = radius
            _check_extent_inside(r, where, center, np.full(3, radius), box)
        else:
            semi = np.array(r.get("semi_axes_mm", "vec3", check=lambda v: min(v) > 0,
                                  expected="three semi-axes > 0 mm")) * MM
            fields["semi_axes_m"] = tuple(semi)
            _check_extent_inside(r, where, center, semi, box)
    r.done()
    return Inclusion(kind=kind, name=name, tissue=tissue, **fields)


def _mm(v_m) -> list[float]:
    return [round(float(v) / MM, 6) for v in v_m]


def _check_extent_inside(r: _Reader, where, center, half_extent, box: Box):
    if np.any(center - half_extent < box.lower_m) or np.any(center + half_extent > box.upper_m):
        r.fail(where, f"centre {_mm(center)} mm, half-extent {_mm(half_extent)} mm",
               "an inclusion that lies inside the phantom box")


def _check_cross_section_inside(r: _Reader, where, center, axis, radius, box: Box):
    # Across the axis the cylinder must stay inside the box; along the axis it may run through the walls.
    for k in range(3):
        reach = radius * math.sqrt(max(0.0, 1 - axis[k] ** 2))
        if center[k] - reach < box.lower_m[k] - 1e-12 or center[k] + reach > box.upper_m[k] + 1e-12:
            r.fail(where, f"centre {_mm(center)} mm, radius {radius / MM:g} mm",
                   "a cylinder whose cross-section lies inside the phantom box")


def _read_probe(data: Any, source: str) -> Probe:
    r = _Reader(data, "probe", source)
    p = Probe(
        name=r.get("name", "str", "probe"),
        n_elements=r.get("elements", "int", check=lambda v: 1 <= v <= 4096, expected="1..4096 elements"),
        pitch_m=r.get("pitch_mm", "float", check=_positive, expected="> 0 mm") * MM,
        element_width_m=r.get("element_width_mm", "float", check=_positive, expected="> 0 mm") * MM,
        center_frequency_hz=r.get("center_frequency_MHz", "float", check=lambda v: 0.1 <= v <= 100,
                                  expected="in [0.1, 100] MHz") * MHZ,
        fractional_bandwidth=r.get("fractional_bandwidth", "float", check=lambda v: 0 < v <= 2,
                                   expected="in (0, 2] (0.77 = 77 %)"),
        element_height_m=r.get("element_height_mm", "float", check=_positive, expected="> 0 mm") * MM,
        elevation_focus_m=r.get("elevation_focus_mm", "float", math.inf, _positive, "> 0 mm") * MM,
        face_length_m=r.get("face_length_mm", "float", check=_positive, expected="> 0 mm") * MM,
        face_width_m=r.get("face_width_mm", "float", check=_positive, expected="> 0 mm") * MM,
        fillet_radius_m=r.get("fillet_radius_mm", "float", 0.0, lambda v: v >= 0, ">= 0 mm") * MM,
        body_height_m=r.get("body_height_mm", "float", 30.0, _positive, "> 0 mm") * MM,
        imaging_depth_m=r.get("imaging_depth_mm", "float", check=_positive, expected="> 0 mm") * MM,
    )
    r.done()
    if p.element_width_m > p.pitch_m:
        r.fail("probe.element_width_mm", p.element_width_m / MM, f"<= pitch_mm ({p.pitch_m / MM:g})")
    if 2 * p.fillet_radius_m > min(p.face_length_m, p.face_width_m):
        r.fail("probe.fillet_radius_mm", p.fillet_radius_m / MM, "at most half the face's smaller side")
    if (p.n_elements - 1) * p.pitch_m + p.element_width_m > p.face_length_m + 1e-9:
        r.fail("probe.face_length_mm", p.face_length_m / MM,
               f">= the array length {((p.n_elements - 1) * p.pitch_m + p.element_width_m) / MM:g} mm")
    return p


def _read_acquisition(data: Any, source: str, probe: Probe) -> Acquisition:
    r = _Reader(data, "acquisition", source)
    n = r.get("plane_waves", "int", 21, lambda v: 1 <= v <= 256, "1..256 plane waves")
    steer = r.get("steering_deg", "vec2", (-10.0, 10.0), lambda v: -45 <= v[0] <= v[1] <= 45,
                  "[min, max] degrees with -45 <= min <= max <= 45")
    crop_x = r.get("crop_x_mm", "vec2", (-15.0, 15.0), lambda v: v[0] < v[1], "[min, max] mm, min < max")
    crop_z = r.get("crop_z_mm", "vec2", (0.0, 20.0), lambda v: 0 <= v[0] < v[1], "[min, max] mm, 0 <= min < max")
    if crop_z[1] * MM > probe.imaging_depth_m + 1e-12:
        r.fail("acquisition.crop_z_mm", list(crop_z), f"a depth range within the probe's imaging depth "
               f"({probe.imaging_depth_m / MM:g} mm)")
    a = Acquisition(
        n_plane_waves=n,
        steering_min_rad=math.radians(steer[0]), steering_max_rad=math.radians(steer[1]),
        dynamic_range_db=r.get("dynamic_range_dB", "float", 40.0, lambda v: 1 <= v <= 120, "in [1, 120] dB"),
        crop_x_m=(crop_x[0] * MM, crop_x[1] * MM), crop_z_m=(crop_z[0] * MM, crop_z[1] * MM),
        pixel_size_m=r.get("pixel_size_mm", "float", 0.1, lambda v: 0.005 <= v <= 2, "in [0.005, 2] mm") * MM,
        speed_of_sound_m_s=r.get("speed_of_sound_m_s", "float", 1540.0, lambda v: 300 <= v <= 5000,
                                 "in [300, 5000] m/s"),
        sampling_factor=r.get("sampling_factor", "float", 4.0, lambda v: 2 <= v <= 32,
                              "fs / fc in [2, 32] (Nyquist needs >= 2)"),
        attenuation_db_cm_mhz=r.get("attenuation_dB_cm_MHz", "float", 0.5, lambda v: 0 <= v <= 10,
                                    "in [0, 10] dB/cm/MHz"),
        receive_f_number=r.get("receive_f_number", "float", 1.5, lambda v: 0 <= v <= 10,
                               "in [0, 10] (0 = full aperture)"),
        elevation_slab_m=r.get("elevation_slab_mm", "float", probe.element_height_m / MM,
                               lambda v: 0 < v <= 50, "in (0, 50] mm") * MM,
        preset=r.get("preset", "str", "fast", lambda v: v in PRESETS, f"one of {PRESETS}"),
        gain_db=r.get("gain_dB", "float", 0.0, lambda v: -60 <= v <= 60, "in [-60, 60] dB"),
        normalize_per_frame=r.get("normalize_per_frame", "bool", False),
        **_read_tgc(r),
    )
    r.done()
    return a


def _read_tgc(r: _Reader) -> dict:
    """acquisition.tgc_depths_mm / tgc_gains_dB: the time-gain compensation curve, one gain per depth."""
    depths = r.get("tgc_depths_mm", "section", [0.0])
    gains = r.get("tgc_gains_dB", "section", [0.0])
    for key, values, check, expected in (
            ("tgc_depths_mm", depths, lambda v: v >= 0, "depths >= 0 mm"),
            ("tgc_gains_dB", gains, lambda v: -60 <= v <= 60, "gains in [-60, 60] dB")):
        if (not isinstance(values, list) or not values
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and check(v)
                           for v in values)):
            r.fail(r.path(key), values, f"a non-empty list of {expected}")
    if len(gains) != len(depths):
        r.fail(r.path("tgc_gains_dB"), gains, f"one gain per depth of tgc_depths_mm ({len(depths)})")
    if any(b <= a for a, b in zip(depths, depths[1:])):
        r.fail(r.path("tgc_depths_mm"), depths, "strictly increasing depths")
    return {"tgc_depths_m": tuple(float(d) * MM for d in depths), "tgc_gains_db": tuple(float(g) for g in gains)}
