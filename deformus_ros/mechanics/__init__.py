"""Stages A and C, mechanics: the tissue's elasticity and the probe's contact with it.

- `mesh`: the conforming tetrahedral mesh of the scene (gmsh), cached.
- `assembly`: the stiffness (scikit-fem), supports, top-surface areas, the factorisation; cached.
- `solver`: MKL PARDISO (factorisation, Schur complement) with SciPy's SuperLU as the fallback.
- `condensation`: the stiffness condensed onto the tile of top surface the probe touches, built lazily.
- `contact`: the active-set contact and adhesion friction on a tile, and each frame's status checks.
- `fields`: the displacement anywhere in the mesh: point location, interpolation, det F.
"""
from .assembly import Mechanics, precompute
from .contact import ContactError, ContactResult, solve_contact
from .fields import displacement_at, displacement_bounds_in_box, locate_points

__all__ = ["ContactError", "ContactResult", "Mechanics", "displacement_at", "displacement_bounds_in_box",
           "locate_points", "precompute", "solve_contact"]
