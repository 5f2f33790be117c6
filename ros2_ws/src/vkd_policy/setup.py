"""Build script for the vkd_policy ament_python package."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "vkd_policy"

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
    description="Frozen encoder, distilled heads and head_node",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "head_node = vkd_policy.head_node:main",
        ],
    },
)
