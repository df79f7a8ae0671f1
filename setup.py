from pathlib import Path

from setuptools import find_packages, setup

package_name = "deformus_ros"
# Scene files and the label volumes they load.
config_files = [str(p) for pattern in ("*.yaml", "*.nii.gz") for p in Path("config").rglob(pattern)]
data_files = [
    ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
    ("share/" + package_name, ["package.xml"]),
]
for directory in sorted({str(Path(f).parent) for f in config_files}):
    data_files.append((f"share/{package_name}/{directory}",
                       sorted(f for f in config_files if str(Path(f).parent) == directory)))

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["tests"]),
    data_files=data_files,
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="deformus_ros maintainers",
    description="Deformation-aware handheld ultrasound simulator (ROS 2 Jazzy)",
    license="BSD-3-Clause",
    entry_points={
        "console_scripts": [
            "deformus = deformus_ros.cli:main",
            "deformus_node = deformus_ros.node:main",
        ],
    },
)
