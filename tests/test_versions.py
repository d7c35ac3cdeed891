"""The environment the suite runs in is the pinned one: constraints.txt, pyproject and
the installed packages agree (MuJoCo and MJX above all, a matched pair)."""
import importlib.metadata
import os
import re
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def constraints() -> dict[str, str]:
    """name -> version of every `name==version` line of constraints.txt (names normalised).
    A name listed twice is an error: tools/device_wheels.sh would hand both lines on as one
    requirement and the device would go without that wheel."""
    pins = {}
    with open(os.path.join(ROOT, "constraints.txt")) as fh:
        for line in fh:
            line = line.split("#")[0].strip()
            if line:
                name, sep, version = line.partition("==")
                assert sep, f"constraints.txt: {line!r} is not name==version"
                key = re.sub(r"[-_.]+", "-", name).lower()
                assert key not in pins, f"constraints.txt lists {name!r} twice"
                pins[key] = version
    return pins


def pyproject_pins() -> dict[str, str]:
    """name -> version of the exact (==) runtime pins in pyproject.toml."""
    text = open(os.path.join(ROOT, "pyproject.toml")).read()
    deps = text[text.index("dependencies = ["):text.index("]", text.index("dependencies = ["))]
    return {m.group(1).lower(): m.group(2) for m in re.finditer(r'"([A-Za-z0-9_.-]+)==([^"]+)"', deps)}


@pytest.mark.parametrize("name", ["mujoco", "mujoco-core", "mujoco-mjx"])
def test_installed_mujoco_and_mjx_are_the_pinned_pair(name):
    assert importlib.metadata.version(name) == constraints()[name]


def test_mujoco_and_mjx_are_one_release():
    pins = constraints()
    assert pins["mujoco"] == pins["mujoco-core"] == pins["mujoco-mjx"], pins


def test_pyproject_pins_match_constraints():
    pins, exact = constraints(), pyproject_pins()
    assert {"mujoco", "mujoco-mjx"} <= exact.keys(), exact
    for name, version in exact.items():
        assert pins[name] == version, (name, version, pins[name])


@pytest.mark.skipif(sys.version_info[:2] != (3, 11), reason="constraints.txt is the Python 3.11 (CPU) set")
def test_every_installed_package_is_at_its_constraint():
    """Nothing in the test environment drifted from constraints.txt or is missing from it
    (the suite runs in a fresh venv built from it: tools/test.sh)."""
    pins = constraints()
    off = []
    for dist in importlib.metadata.distributions():
        name = re.sub(r"[-_.]+", "-", dist.metadata["Name"]).lower()
        if name in ("pip", "setuptools", "wheel", "s2p-jax"):
            continue
        if name not in pins:
            off.append(f"{name} {dist.version} is not in constraints.txt")
        elif dist.version != pins[name]:
            off.append(f"{name} {dist.version} != {pins[name]}")
    assert not off, off
