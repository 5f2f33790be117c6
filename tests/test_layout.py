"""The workspace layout: ament_python packages whose every executable resolves through the ament index."""
from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from importlib.metadata import distribution
from pathlib import Path

import pytest
from ament_index_python.packages import get_package_prefix, get_packages_with_prefixes

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("vkd_env", "vkd_policy", "vkd_train")


@pytest.mark.parametrize("pkg", PACKAGES)
def test_package_xml_is_format3_ament_python_with_real_dependencies(pkg):
    src = ROOT / "ros2_ws" / "src" / pkg
    root = ET.parse(src / "package.xml").getroot()
    assert root.tag == "package" and root.get("format") == "3"
    assert root.findtext("name") == pkg
    assert root.find("export").findtext("build_type") == "ament_python"
    deps = {e.text for e in root if e.tag.endswith("depend")}
    assert {"rclpy", "python3-numpy"} <= deps
    for marker in ("setup.py", "setup.cfg", f"resource/{pkg}", f"{pkg}/__init__.py"):
        assert (src / marker).is_file(), marker


def test_every_package_is_in_the_ament_index():
    indexed = get_packages_with_prefixes()
    for pkg in PACKAGES:
        assert pkg in indexed, f"{pkg} missing from AMENT_PREFIX_PATH={os.environ.get('AMENT_PREFIX_PATH')}"


@pytest.mark.parametrize("pkg", PACKAGES)
def test_every_console_script_resolves_to_lib_pkg_exe(pkg):
    scripts = [ep for ep in distribution(pkg).entry_points if ep.group == "console_scripts"]
    assert scripts, f"{pkg} declares no executables"
    for ep in scripts:
        exe = Path(get_package_prefix(pkg)) / "lib" / pkg / ep.name
        assert exe.is_file() and os.access(exe, os.X_OK), exe
        module = ep.value.split(":")[0]
        assert __import__(module, fromlist=["main"]).main is not None


def test_requirements_are_pinned_in_one_place():
    lines = [l.strip() for l in (ROOT / "requirements.txt").read_text().splitlines()]
    pins = [l for l in lines if l and not l.startswith("#")]
    assert pins and all("==" in l for l in pins), [l for l in pins if "==" not in l]
    names = {l.split("==")[0].split("[")[0].lower() for l in pins}
    for needed in ("ros-jazzy-rclpy", "torch", "gymnasium", "stable-baselines3", "pennylane",
                   "pennylane-lightning", "opencv-python-headless", "mcap", "mcap-ros2-support",
                   "rosbags", "matplotlib", "tqdm"):
        assert needed in names, needed
    assert "torch==2.13.0" in pins
