"""Between stages C and D: which array elements are acoustically coupled to the tissue.

Sound crosses from the probe into tissue only through contact or coupling gel; across air it is reflected
almost entirely. An element is coupled when the (deformed) tissue surface, seen along the beam from the
element's centre on the face, lies within the scene's gel-layer thickness of the face. Uncoupled elements
neither transmit nor receive, so a probe held in the air shows no echoes and a tilted probe that touches with
one end images through that end only. Gel is modelled as acoustically transparent and anechoic (its speed of
sound and impedance are close to soft tissue's): it adds no delay and no echoes of its own.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from .mechanics.mesh import LEVEL_SIZES_M
from .pose import Pose
from .scene import Scene

# Contact is solved at the mesh nodes; between them the interpolated surface can stand off the curved fillet
# by a few micrometres. Well below a wavelength (0.2 mm at 7.6 MHz), so still coupled.
CONTACT_TOLERANCE_M = 20e-6


def coupled_elements(scene: Scene, pose: Pose,
                     displacement_at: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
    """(n_elements,) bool, in array order: whether each element sends and receives through tissue.

    `displacement_at(points)`: the tissue's displacement at reference points (NaN where there is no tissue),
    None when nothing deformed."""
    probe = scene.probe
    beam = pose.rotation[:, 2]
    centres = pose.to_phantom(np.stack([probe.element_x_m, np.zeros(probe.n_elements),
                                        np.zeros(probe.n_elements)], axis=1))
    if beam[2] >= 0.0:  # looking up or along the skin: no surface ahead (the pipeline refuses such poses)
        return np.zeros(probe.n_elements, dtype=bool)
    # Along the beam from each element to the undeformed skin (negative: the face is below it).
    skin = scene.skin
    along = skin.beam_depth(centres, beam)
    on_top = np.isfinite(along)
    along = np.where(on_top, along, np.inf)
    surface = centres + np.where(on_top, along, 0.0)[:, None] * beam
    surface[on_top, 2] = skin.height_at(surface[on_top, :2])  # exactly on it (a flat top: z = 0)
    if displacement_at is not None:
        # The skin there has moved by u; its distance from the face along the beam changes by u . beam.
        # (A curved skin is sampled just inside the tissue: between its nodes the mesh's skin is a chord.)
        along = along + displacement_at(surface + skin.sample_depth_m * beam) @ beam
    with np.errstate(invalid="ignore"):
        coupled = on_top & (along <= scene.coupling.gel_thickness_m + CONTACT_TOLERANCE_M)
    if displacement_at is None:  # undeformed skin: no mesh node can have come loose
        return coupled
    return _closed_below_resolution(coupled, probe.pitch_m, LEVEL_SIZES_M[scene.mesh.level][0])


def _closed_below_resolution(coupled: np.ndarray, pitch_m: float, skin_element_m: float) -> np.ndarray:
    """`coupled` with every run of uncoupled elements between two coupled ones that is narrower than one
    skin element filled in. Contact is solved at the mesh's nodes: inside a contact patch a single node can
    come loose (tens of micrometres, its neighbours holding the skin sideways), which the mechanics does not
    resolve as a gap, and it must not blank a few columns of the image."""
    closed = coupled.copy()
    steps = np.diff(np.concatenate([[0], (~coupled).astype(np.int8), [0]]))
    for start, stop in zip(np.flatnonzero(steps == 1), np.flatnonzero(steps == -1)):  # uncoupled [start, stop)
        if start > 0 and stop < len(coupled) and (stop - start) * pitch_m < skin_element_m:
            closed[start:stop] = True
    return closed
