"""Build script for the vkd_env ament_python package."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "vkd_env"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
        ("share/" + PACKAGE, ["package.xml"]),
        ("share/" + PACKAGE + "/config", sorted(glob("config/*.yaml"))),  # example --params-file files
        ("share/" + PACKAGE + "/config", [PACKAGE + "/fastdds.xml"]),  # vkd_env.dds: the Fast DDS profile
    ],
    package_data={PACKAGE: ["fastdds.xml"]},
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="vkd developers",
    maintainer_email="dev@vkd.invalid",
    description="Pixel environments, env_node and camera_node",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "env_node = vkd_env.env_node:main",
            "camera_node = vkd_env.camera_node:main",
        ],
    },
)
