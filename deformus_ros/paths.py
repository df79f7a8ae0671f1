"""Where the package's config files are: the source checkout, or the install space's share/ folder."""
from __future__ import annotations

import os
import sys
from pathlib import Path


def config_dir() -> Path:
    checkout = Path(__file__).resolve().parent.parent / "config"
    if checkout.is_dir():
        return checkout
    prefixes = [sys.prefix] + os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)
    for prefix in filter(None, prefixes):
        installed = Path(prefix) / "share" / "deformus_ros" / "config"
        if installed.is_dir():
            return installed
    raise FileNotFoundError("deformus_ros config/ not found in the checkout, sys.prefix or AMENT_PREFIX_PATH")


def default_scene_path() -> Path:
    return config_dir() / "scenes" / "vessel_phantom.yaml"


def cache_dir() -> Path:
    """On-disk cache for meshes and FEM precomputes (keyed by scene content hash)."""
    root = Path(os.environ.get("DEFORMUS_CACHE", Path.home() / ".cache" / "deformus_ros"))
    root.mkdir(parents=True, exist_ok=True)
    return root
