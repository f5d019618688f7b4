"""The environment the tests run in is the locked one: every direct dependency of pyproject.toml (and of the
``test`` extra) is installed at exactly the version requirements.lock pins, and each pin lies inside the range
pyproject.toml declares. A hand-edited pyproject range or a drifted install fails here; `make lock` refreshes."""
from __future__ import annotations

import re
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

REPO = Path(__file__).resolve().parents[1]
LOCK = REPO / "requirements.lock"


def parse_lock(text: str) -> dict[str, Version]:
    """``name==version`` lines (comments and blanks skipped) -> canonical name -> version."""
    pins: dict[str, Version] = {}
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        m = re.fullmatch(r"([A-Za-z0-9._-]+)==([^\s;]+)", line)
        assert m, f"requirements.lock line is not an exact pin: {raw!r}"
        pins[canonicalize_name(m.group(1))] = Version(m.group(2))
    return pins


def direct_requirements() -> list[Requirement]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    return [Requirement(r) for r in project["dependencies"] + project["optional-dependencies"]["test"]]


def test_parse_lock_hand_made():
    pins = parse_lock("# header\nRerun_SDK==0.46.1\n\ntorch==2.13.0  # cpu\n")
    assert pins == {"rerun-sdk": Version("0.46.1"), "torch": Version("2.13.0")}
    with pytest.raises(AssertionError):
        parse_lock("numpy>=2\n")


def test_every_direct_dependency_is_locked_inside_its_range():
    pins = parse_lock(LOCK.read_text())
    for req in direct_requirements():
        name = canonicalize_name(req.name)
        assert name in pins, f"{req.name} is a direct dependency but requirements.lock does not pin it"
        assert req.specifier.contains(pins[name], prereleases=True), \
            f"requirements.lock pins {req.name}=={pins[name]}, outside pyproject.toml's {req.specifier}"


def test_installed_versions_equal_the_lock():
    pins = parse_lock(LOCK.read_text())
    for req in direct_requirements():
        name = canonicalize_name(req.name)
        installed = Version(metadata.version(req.name))
        # the CPU build of torch carries a local label (2.13.0+cpu); the lock pins the public version
        assert Version(installed.public) == pins[name], \
            f"{req.name} {installed} is installed but requirements.lock pins {pins[name]} (run `make setup`)"
