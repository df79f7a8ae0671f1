import os
from pathlib import Path

import pytest

# Keep ROS tests isolated from anything else on the machine and from parallel runs.
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "OFF")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parent.parent
SCENE = REPO / "config" / "scenes" / "vessel_phantom.yaml"


@pytest.fixture(scope="session")
def scene_path() -> Path:
    return SCENE


@pytest.fixture(scope="session")
def scene():
    from deformus_ros.scene import load_scene
    return load_scene(SCENE)


@pytest.fixture(scope="module")
def isolated_fem_cache(tmp_path_factory):
    """A module's own mesh/FEM caches (disk and memory), so its meshes neither meet nor spoil others'."""
    from deformus_ros.mechanics import assembly
    patch = pytest.MonkeyPatch()
    patch.setenv("DEFORMUS_CACHE", str(tmp_path_factory.mktemp("fem-cache")))
    assembly._MEMORY.clear()
    yield
    assembly._MEMORY.clear()
    patch.undo()
