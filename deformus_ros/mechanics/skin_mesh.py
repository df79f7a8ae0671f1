"""Stage A for a segmented body: the box mesh mapped onto its curved skin.

The body is a height field (`scene.label_volume.skin`): tissue from the bottom z = -depth up to the skin
z = s(x, y) over a rectangle. The mesher meshes the box of that rectangle (graded from the top down, like a
box phantom) and each node is moved along z by z' = s(x, y) + z (s(x, y) + depth) / depth: the top lands on
the skin, the bottom stays, and every column is stretched uniformly (the map's dz'/dz > 0, so no element
inverts). Skin nodes lie exactly on s(x, y); between them the mesh's skin is the piecewise-linear
interpolant, whose largest distance from s is reported (`MeshQuality.skin_error_m`). Element quality is
measured after the map.
"""
from __future__ import annotations

import numpy as np


def onto_skin(skin, box, nodes_m: np.ndarray) -> np.ndarray:
    """Nodes of the box mesh (z in [-depth, 0]) mapped onto the body under the skin."""
    out = np.array(nodes_m, dtype=float)
    top = skin.height_at(out[:, :2])
    out[:, 2] = top + out[:, 2] * (top + box.depth_m) / box.depth_m
    out[nodes_m[:, 2] == 0.0, 2] = top[nodes_m[:, 2] == 0.0]  # exactly on the skin
    return out


def signed_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    a, b, c, d = (nodes[tets[:, k]] for k in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


def tet_gamma(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """gmsh's gamma: 3 x inscribed radius / circumscribed radius (1 for a regular tetrahedron)."""
    p = nodes[tets]
    a, b, c = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
    six_volume = np.abs(np.einsum("ij,ij->i", a, np.cross(b, c)))
    faces = [(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)]
    area = sum(0.5 * np.linalg.norm(np.cross(p[:, f[1]] - p[:, f[0]], p[:, f[2]] - p[:, f[0]]), axis=1)
               for f in faces)
    inscribed = six_volume / (2.0 * area)  # 3 V / A
    centre = (np.einsum("ij,ij->i", a, a)[:, None] * np.cross(b, c) + np.einsum("ij,ij->i", b, b)[:, None]
              * np.cross(c, a) + np.einsum("ij,ij->i", c, c)[:, None] * np.cross(a, b)) / six_volume[:, None] / 2
    return 3.0 * inscribed / np.linalg.norm(centre, axis=1)


def skin_error_m(skin, nodes: np.ndarray, tets: np.ndarray) -> float:
    """Largest vertical distance between the mesh's skin (its facets whose corners all lie on the skin) and
    the skin itself, sampled at each facet's centroid and edge midpoints."""
    on = skin.on_skin(nodes)
    faces = tets[:, [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]].reshape(-1, 3)
    faces = faces[np.all(on[faces], axis=1)]
    if not len(faces):
        return 0.0
    p = nodes[faces]
    samples = np.concatenate([p.mean(axis=1), (p[:, 0] + p[:, 1]) / 2, (p[:, 1] + p[:, 2]) / 2,
                              (p[:, 2] + p[:, 0]) / 2])
    return float(np.nanmax(np.abs(samples[:, 2] - skin.height_at(samples[:, :2]))))
