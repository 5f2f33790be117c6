"""Build script for the vkd_train ament_python package."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "vkd_train"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", sorted(glob("config/*.yaml"))),  # example --params-file files
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="vkd developers",
    maintainer_email="dev@vkd.invalid",
    description="Teachers, recorder, datasets, distillation, evaluation and the vkd CLI",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "vkd = vkd_train.cli:main",
            "recorder = vkd_train.nodes.recorder:main",
            "player = vkd_train.nodes.player:main",
        ],
    },
)
