"""Sample anatomy made here (no data can be downloaded): a forearm cross-section as a NIfTI label volume.

The limb lies along y with its volar side up (+z, where the probe is), resting on its support: the
cross-section is the upper half of an ellipse over a block down to the support, a shape the curved-skin model
(a height field over x-y) can mesh. The volume stops short of the limb's sides, where the skin turns vertical:
at |x| = 27 mm it slopes at 46 degrees, and there the mechanics' traction-free side faces cut the limb, as a
box phantom's do. Layers follow the skin at fixed depths (a Euclidean distance transform from the air): skin,
subcutaneous fat, then muscle; two bones (radius and ulna: a cortical shell round a medullary canal), a radial
artery and a superficial vein. The dome flattens a little along y (its width stays, so the footprint is a
rectangle). Everything is a pure function of the arguments, so the file is bit-identical wherever it is made.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

# Label values written to the file (the scene maps them to materials).
FOREARM_LABELS = {"air": 0, "skin": 1, "fat": 2, "muscle": 3, "artery": 4, "vein": 5, "cortical_bone": 6,
                  "bone_marrow": 7}


@dataclass(frozen=True)
class ForearmShape:
    """Sizes in mm (a mid-forearm of an adult: about 64 mm wide and 45 mm thick)."""
    half_width_mm: float = 32.0  # ellipse semi-axis along x
    volume_half_width_mm: float = 27.0  # the volume's extent along x (where the skin is still a mild slope)
    dome_height_mm: float = 22.0  # ellipse semi-axis along z, above the block
    block_height_mm: float = 18.0  # from the support up to the ellipse's equator
    taper: float = 0.06  # relative shrink of the dome and what is in it from y = -L/2 to y = +L/2
    skin_mm: float = 1.5
    fat_mm: float = 4.0
    # (x centre, depth below the top of the dome, outer radius, cortex thickness), mm
    radius_bone: tuple = (13.0, 19.0, 7.0, 2.5)
    ulna_bone: tuple = (-13.0, 21.0, 6.5, 2.5)
    # (x centre, depth below the skin over it, radius), mm
    artery: tuple = (6.0, 7.0, 1.4)
    vein: tuple = (-6.0, 4.0, 1.8)


def forearm_labels(voxel_mm: float = 0.5, length_mm: float = 60.0, air_above_mm: float = 4.0,
                   shape: ForearmShape = ForearmShape()) -> np.ndarray:
    """Label volume (nx, ny, nz) uint8, axes x (across), y (along the arm), z (up), voxel centres on a grid
    of `voxel_mm` from the support (z = 0) up to `air_above_mm` above the skin."""
    from scipy.ndimage import distance_transform_edt

    width = 2 * shape.volume_half_width_mm
    height = shape.block_height_mm + shape.dome_height_mm + air_above_mm
    nx, ny, nz = (int(round(v / voxel_mm)) for v in (width, length_mm, height))
    x = (np.arange(nx) + 0.5) * voxel_mm - width / 2
    y = (np.arange(ny) + 0.5) * voxel_mm - length_mm / 2
    z = (np.arange(nz) + 0.5) * voxel_mm
    X, Y, Z = np.meshgrid(x, y, z, indexing="ij")
    scale = 1.0 - shape.taper * (Y / length_mm + 0.5)  # 1 at y = -L/2, 1 - taper at +L/2
    a, b = shape.half_width_mm, shape.dome_height_mm * scale
    above = Z - shape.block_height_mm
    body = (np.abs(X) <= a) & ((above <= 0) | ((X / a) ** 2 + (above / b) ** 2 <= 1.0))
    # Depth below the skin: distance to the air, with the support below counted as body (not skin).
    padded = np.concatenate([np.ones((nx, ny, 1), bool), body], axis=2)
    depth = distance_transform_edt(padded, sampling=voxel_mm)[:, :, 1:]
    labels = np.zeros(body.shape, dtype=np.uint8)
    labels[body] = FOREARM_LABELS["muscle"]
    labels[body & (depth <= shape.skin_mm + shape.fat_mm)] = FOREARM_LABELS["fat"]
    labels[body & (depth <= shape.skin_mm)] = FOREARM_LABELS["skin"]
    top = shape.block_height_mm + b  # the dome's top at this y
    for cx, below_top, outer, cortex in (shape.radius_bone, shape.ulna_bone):
        r2 = (X - cx * scale) ** 2 + (Z - (top - below_top * scale)) ** 2
        labels[r2 <= (outer * scale) ** 2] = FOREARM_LABELS["cortical_bone"]
        labels[r2 <= ((outer - cortex) * scale) ** 2] = FOREARM_LABELS["bone_marrow"]
    for (cx, below_skin, radius), name in ((shape.artery, "artery"), (shape.vein, "vein")):
        skin_z = shape.block_height_mm + b * np.sqrt(np.clip(1 - (cx * scale / a) ** 2, 0, 1))
        r2 = (X - cx * scale) ** 2 + (Z - (skin_z - below_skin)) ** 2
        labels[r2 <= radius ** 2] = FOREARM_LABELS[name]
    return labels


def write_label_nifti(path: str | Path, labels: np.ndarray, voxel_mm: float) -> Path:
    """A NIfTI-1 file (gzip when the name ends .gz) with an axis-aligned affine of `voxel_mm` voxels, written
    deterministically (no time stamp in the gzip header)."""
    import gzip

    import nibabel

    path = Path(path)
    affine = np.diag([voxel_mm, voxel_mm, voxel_mm, 1.0])
    image = nibabel.Nifti1Image(np.asarray(labels, dtype=np.uint8), affine)
    image.header.set_xyzt_units("mm")
    raw = image.to_bytes()
    if path.name.endswith(".gz"):
        raw = gzip.compress(raw, compresslevel=9, mtime=0)
    path.write_bytes(raw)
    return path
