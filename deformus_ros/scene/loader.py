"""Loading a scene file: YAML in mm / kPa / MHz / degrees with the unit in every key name, converted to SI
once, here, into the dataclasses of `model.py` and the inclusion kinds. Validation errors name the file, the
key path, the value and what was expected, so a user can fix a scene without reading this code.
"""
from __future__ import annotations

import copy
import json
import math
import re
from pathlib import Path
from typing import Any, Callable

import numpy as np
import yaml

from .inclusions import Cylinder, Ellipsoid, HollowCylinder, Inclusion, Layer, Sphere
from .label_volume import AIR, SKIN_MODEL, LabelVolume, read_label_volume
from .model import (EFFECT_NAMES, EFFECT_VALUES, KPA, MECHANICS_MODELS, MESH_LEVELS, MHZ, MM, PRESETS, Acquisition,
                    Box, Coupling, Friction, Material, MechanicsModel, MeshSettings, Probe, Scatterers, Scene,
                    SceneError, Transform)
from .surface_mesh import SurfaceMesh, read_surface_mesh

INCLUSION_KINDS = ("hollow_cylinder", "cylinder", "sphere", "ellipsoid", "layer", "surface_mesh")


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

    base_dir = Path(source).parent if source != "<dict>" else Path.cwd()
    ph = _Reader(top.get("phantom", "section"), "phantom", source)
    label_volume = None
    if "label_volume" in ph.data:
        label_volume = _read_label_volume(ph.get("label_volume", "section"), source, base_dir, material_names)
        for key in ("size_x_mm", "size_y_mm", "depth_mm", "tissue"):
            if key in ph.data:
                raise SceneError(f"{source}: phantom.{key}: got {ph.data[key]!r} beside phantom.label_volume, "
                                 "whose body sets the phantom's size and tissue: remove the key")
        box, background = label_volume.box, ""
    else:
        box = Box(ph.get("size_x_mm", "float", check=_positive, expected="> 0 mm") * MM,
                  ph.get("size_y_mm", "float", check=_positive, expected="> 0 mm") * MM,
                  ph.get("depth_mm", "float", check=_positive, expected="> 0 mm") * MM)
        background = tissue_name(ph, "tissue")
        if next(m for m in materials if m.name == background).void:
            raise SceneError(f"{source}: phantom.tissue: got {background!r}, expected a solid (non-void) material")
    ph.done()

    inclusions_raw = top.get("inclusions", "section", [])
    if not isinstance(inclusions_raw, list):
        top.fail("inclusions", inclusions_raw, "a list of inclusions")
    inclusions = tuple(_read_inclusion(item, f"inclusions.{i}", source, box, tissue_name, base_dir)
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
    level = me.get("level", "str", "default", lambda v: v in MESH_LEVELS, f"one of {MESH_LEVELS}")
    order = me.get("element_order", "int", 2 if stiffest_nu >= 0.49 else 1, lambda v: v in (1, 2), "1 or 2")
    # The coarse level trades accuracy for speed; at the others linear tetrahedra are meshed and formulated
    # to agree with converged quadratic ones. They need two across a thin wall to bend it (one gives a lumen
    # squeezed 20 % too little; one quadratic element bends it as well as finer ones do), and they lock at the
    # tissue's nu = 0.45 unless they share their volume change: four a volume patch come within 1 % in force
    # (each its own: 6 % too stiff), for about 1.4x the field recovery's time.
    accurate_linear = order == 1 and level != "coarse"
    across = 2 if accurate_linear else 0
    patch = me.get("elements_per_volume_patch", "int", 4 if accurate_linear else 1, lambda v: 1 <= v <= 16,
                   "an integer in [1, 16] (1: each element its own volume)")
    if order == 2 and patch != 1:
        raise SceneError(f"{source}: mesh.elements_per_volume_patch: got {patch} with element_order 2, expected 1: "
                         "volume patches are for linear tetrahedra")
    mesh = MeshSettings(level, order, me.get("elements_across_wall", "int", across, lambda v: 0 <= v <= 8,
                                             "an integer in [0, 8] (0: the level's sizes only)"), patch)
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

    de = _Reader(top.get("demo", "section", {}), "demo", source)
    demo_trajectory = de.get("trajectory", "str", None, lambda v: v is None or (base_dir / v).is_file(),
                             "a trajectory file (YAML, CSV or MCAP) that exists, relative to the scene")
    de.done()
    if demo_trajectory is not None:
        demo_trajectory = str((base_dir / demo_trajectory).resolve())
    top.done()

    # The files' contents are part of the scene: a changed segmentation must not reuse a cached mesh.
    if label_volume is not None:
        raw["phantom"]["label_volume"].update(file_sha256=label_volume.sha256, skin_model=SKIN_MODEL)
    for item, inclusion in zip(inclusions_raw, inclusions):
        if isinstance(inclusion, SurfaceMesh):
            item["file_sha256"] = inclusion.sha256
    return Scene(name=name, source=source, box=box, background=background, materials=materials,
                 inclusions=inclusions, probe=probe, acquisition=acquisition, friction=friction,
                 scatterers=scatterers, mesh=mesh, effects=effects, tracker_to_phantom=tracker, coupling=coupling,
                 mechanics=mechanics, seed=seed, demo_trajectory=demo_trajectory,
                 resolved=json.dumps(raw, sort_keys=True, default=str), label_volume=label_volume)


def _read_label_volume(data: Any, source: str, base_dir: Path, material_names: list[str]) -> LabelVolume:
    where = "phantom.label_volume"
    r = _Reader(data, where, source)
    path = base_dir / r.get("file", "str", expected="a NIfTI (.nii, .nii.gz) or .npy file, relative to the scene")
    spacing = r.get("spacing_mm", "vec3", None, lambda v: v is None or min(v) > 0, "three voxel sizes > 0 mm")
    labels = r.get("labels", "section", expected=f"a mapping of label value to a material or {AIR!r}")
    r.done()
    if not isinstance(labels, dict) or not labels:
        r.fail(f"{where}.labels", labels, f"a mapping of label value to a material or {AIR!r}")
    mapping = {}
    for value, tissue in labels.items():
        if isinstance(value, bool) or not (isinstance(value, int) or (isinstance(value, str) and value.isdigit())):
            r.fail(f"{where}.labels", value, "integer label values")
        if tissue != AIR and tissue not in material_names:
            r.fail(f"{where}.labels.{value}", tissue, f"{AIR!r} or one of the materials {material_names}")
        mapping[int(value)] = -1 if tissue == AIR else material_names.index(tissue)
    return read_label_volume(path, where, source, mapping, spacing)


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
        shadowing = r.get("shadowing", "bool", False)
        density = r.get("scatterer_density_per_mm3", "float", None, lambda v: v is None or v > 0,
                        "> 0 scatterers per mm^3 (absent: the scene's scatterers.density_per_mm3)")
        r.done()
        out.append(Material(str(name), e_pa, nu, echo, void, shadowing, None if density is None else density / MM**3))
    return tuple(out)


def _read_inclusion(data: Any, where: str, source: str, box: Box, tissue_name, base_dir: Path) -> Inclusion:
    r = _Reader(data, where, source)
    kind = r.get("type", "str", check=lambda v: v in INCLUSION_KINDS, expected=f"one of {INCLUSION_KINDS}")
    name = r.get("name", "str", f"{kind}_{where.split('.')[-1]}")
    tissue = tissue_name(r, "tissue")
    if kind == "layer":
        top = r.get("top_z_mm", "float", check=lambda v: -box.depth_m / MM <= v <= 0,
                    expected=f"in [{-box.depth_m / MM:g}, 0] mm") * MM
        bottom = r.get("bottom_z_mm", "float", check=lambda v: -box.depth_m / MM <= v < top / MM,
                       expected=f"in [{-box.depth_m / MM:g}, top_z_mm) mm") * MM
        r.done()
        return Layer(name, tissue, top, bottom)
    if kind == "surface_mesh":
        path = base_dir / r.get("file", "str", expected="a closed surface mesh file, relative to the scene")
        unit = r.get("file_unit_mm", "float", 1.0, _positive, "> 0 mm (the length of one file unit)")
        translation = np.array(r.get("translation_mm", "vec3", (0.0, 0.0, 0.0))) * MM
        r.done()
        vertices, triangles, digest = read_surface_mesh(path, where, source, unit * MM)
        vertices = vertices + translation
        lower, upper = vertices.min(axis=0), vertices.max(axis=0)
        if np.any(lower < box.lower_m) or np.any(upper > box.upper_m):
            r.fail(where, f"{str(path)!r} spans {_mm(lower)}..{_mm(upper)} mm", "a surface inside the phantom box "
                   f"{_mm(box.lower_m)}..{_mm(box.upper_m)} mm")
        return SurfaceMesh(name, tissue, str(path), vertices, triangles, digest)
    center = np.array(r.get("center_mm", "vec3")) * MM
    if not (np.all(center > box.lower_m) and np.all(center < box.upper_m)):
        r.fail(f"{where}.center_mm", [float(v) for v in center / MM], "a point inside the phantom box "
               f"x, y in (+-{box.size_x_m / 2 / MM:g}, +-{box.size_y_m / 2 / MM:g}) mm, "
               f"z in ({-box.depth_m / MM:g}, 0) mm")
    centre = tuple(float(v) for v in center)
    if kind in ("cylinder", "hollow_cylinder"):
        axis = np.array(r.get("axis", "vec3", (0.0, 1.0, 0.0)))
        if np.linalg.norm(axis) == 0:
            r.fail(f"{where}.axis", list(axis), "a non-zero direction")
        axis = tuple(float(v) for v in axis / np.linalg.norm(axis))
        length = r.get("length_mm", "float", math.inf, _positive, "> 0 mm") * MM
        outer = r.get("outer_diameter_mm", "float", check=_positive, expected="> 0 mm") * MM / 2
        if kind == "hollow_cylinder":
            inner = r.get("inner_diameter_mm", "float", check=_positive,
                          expected="> 0 mm and < outer_diameter_mm") * MM / 2
            if inner >= outer:
                r.fail(f"{where}.inner_diameter_mm", inner * 2 / MM,
                       f"less than outer_diameter_mm ({outer * 2 / MM:g})")
            inclusion = HollowCylinder(name, tissue, centre, axis, length, outer, inner, tissue_name(r, "lumen_tissue"))
        else:
            inclusion = Cylinder(name, tissue, centre, axis, length, outer)
        _check_cross_section_inside(r, where, center, np.asarray(axis), outer, box)
    elif kind == "sphere":
        radius = r.get("diameter_mm", "float", check=_positive, expected="> 0 mm") * MM / 2
        _check_extent_inside(r, where, center, np.full(3, radius), box)
        inclusion = Sphere(name, tissue, centre, radius)
    else:
        semi = np.array(r.get("semi_axes_mm", "vec3", check=lambda v: min(v) > 0,
                              expected="three semi-axes > 0 mm")) * MM
        _check_extent_inside(r, where, center, semi, box)
        inclusion = Ellipsoid(name, tissue, centre, tuple(float(v) for v in semi))
    r.done()
    return inclusion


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
