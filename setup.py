"""ament_python package: `colcon build` installs `lib/semcond_ros/localizer`; pip installs console scripts."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "semcond_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["semcond_core", "semcond_core.*", "semcond_ros", "semcond_ros.*", "benchmarks"]),
    package_data={"semcond_core": ["weights/*.pt", "weights/*.yaml", "weights/*.json"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/launch", glob("launch/*.py")),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="semcond maintainers",
    maintainer_email="maintainers@semcond.dev",
    description="Semantically conditioned local features for ROS 2 visual localization.",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "semcond = semcond_core.cli:main",
            "localizer = semcond_ros.localizer_node:main",
        ],
    },
)
