"""Stage A input: the scene (geometry, materials, probe, acquisition, friction, effects, seed).

- `model`: the SI dataclasses and `tissue_labels`;
- `loader`: scene files (YAML, mm / kPa / MHz / degrees) to the model, with validation and overrides;
- `inclusions`: the analytic inclusion kinds; `surface_mesh`: closed surface meshes; `label_volume`: a
  segmentation as the body, with its curved skin.
"""
from .inclusions import Cylinder, Ellipsoid, HollowCylinder, Inclusion, Layer, Sphere
from .label_volume import AIR, HeightFieldSkin, LabelVolume
from .loader import INCLUSION_KINDS, apply_override, load_scene, load_yaml, scene_from_dict
from .model import (EFFECT_NAMES, EFFECT_VALUES, KPA, MECHANICS_MODELS, MESH_LEVELS, MHZ, MM, PRESETS, Acquisition,
                    Box, Coupling, Friction, Material, MechanicsModel, MeshSettings, Probe, Scatterers, Scene,
                    SceneError, Transform, tissue_labels)
from .surface_mesh import SurfaceMesh

__all__ = ["AIR", "Acquisition", "Box", "Coupling", "Cylinder", "EFFECT_NAMES", "EFFECT_VALUES", "Ellipsoid",
           "Friction", "HeightFieldSkin", "HollowCylinder", "INCLUSION_KINDS", "Inclusion", "KPA", "LabelVolume",
           "Layer", "MECHANICS_MODELS", "MESH_LEVELS", "MHZ", "MM", "Material", "MechanicsModel", "MeshSettings",
           "PRESETS", "Probe", "Scatterers", "Scene", "SceneError", "Sphere", "SurfaceMesh", "Transform",
           "apply_override", "load_scene", "load_yaml", "scene_from_dict", "tissue_labels"]
