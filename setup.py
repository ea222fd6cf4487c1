"""Map the top-level layer folders onto one installed namespace, ``ammr.*``.

DESIGN.md puts each layer in its own top-level folder; installing them as top-level
packages would clash with other distributions (``tools``, ``protocol``, ``bridge``), so each
folder ``X`` becomes the package ``ammr.X``. Editable installs keep working because
setuptools records the same mapping in its editable finder.
"""

from setuptools import find_packages, setup

LAYERS = ("firmware_spec", "protocol", "kinematics", "runtime", "plant_models", "bridge", "hil_tests", "tools")

package_dir = {"ammr": "ammr"}
packages = ["ammr"] + [f"ammr.{p}" for p in find_packages("ammr")]
for layer in LAYERS:
    package_dir[f"ammr.{layer}"] = layer
    packages.append(f"ammr.{layer}")
    packages += [f"ammr.{layer}.{p}" for p in find_packages(layer)]

setup(
    packages=packages,
    package_dir=package_dir,
    package_data={
        "ammr.firmware_spec": ["*.dbc", "*.toml", "c/*.c", "c/*.h", "c/*.txt", "c/*.md"],
        "ammr.plant_models": ["fmu_src/*", "data/*.toml", "data/scenarios/*.toml"],
        "ammr.tools": ["templates/*.in"],
    },
    include_package_data=True,
)
