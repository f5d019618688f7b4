"""A ``.rrd`` written by ``viewers.record`` (``beverse record``) opens with the studio blueprint active: the file
holds the blueprint store (with the studio's views) and a BlueprintActivationCommand for exactly that blueprint
with ``make_active: true``.

rerun 0.46's Python ``RrdReader`` lists the blueprint stores but not the activation commands, so the command is
read with rerun's own ``rerun rrd print`` (the CLI shipped in the rerun-sdk wheel)."""
from __future__ import annotations

import re
import subprocess

from rerun.chunk import RrdReader

from beverse.config import CAMERA_NAMES
from viewers.record import APPLICATION_ID, write_recording
from viewers.rerun_live import rerun_executable

ACTIVATION = re.compile(r'BlueprintActivationCommand\(StoreId\(Blueprint, "([^"]+)", "([^"]+)"\), '
                        r"make_active: (true|false), make_default: (true|false)\)")


def activation_commands(path) -> list[tuple[str, str, bool, bool]]:
    """(application id, blueprint id, make_active, make_default) of every activation command in an .rrd."""
    out = subprocess.run([rerun_executable(), "rrd", "print", str(path)], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return [(a, b, act == "true", dflt == "true") for a, b, act, dflt in ACTIVATION.findall(out.stdout)]


def test_recording_opens_with_the_studio_blueprint_active(tmp_path):
    path = tmp_path / "empty.rrd"
    assert write_recording([], path) == 0  # the blueprint is written independently of any frame
    reader = RrdReader(str(path))
    blueprints = reader.blueprints()
    assert len(blueprints) == 1 and blueprints[0].application_id == APPLICATION_ID
    commands = activation_commands(path)
    assert commands, "no BlueprintActivationCommand in the file"
    assert {(a, b) for a, b, _, _ in commands} == {(APPLICATION_ID, blueprints[0].recording_id)}
    assert all(active for _, _, active, _ in commands), "the studio blueprint is stored but not made active"
    assert all(default for _, _, _, default in commands)
    # the blueprint store holds the studio layout: a view per camera (named after it) among others
    origins, names = set(), set()
    for ch in reader.stream(store=blueprints[0]):
        rb = ch.to_record_batch()
        for col, acc in (("ViewBlueprint:space_origin", origins), ("ViewBlueprint:display_name", names)):
            if col in rb.schema.names:
                for v in rb.column(col).to_pylist():
                    acc.update(v if isinstance(v, list) else [v])
    for cam in CAMERA_NAMES:
        assert f"world/ego/cameras/{cam}" in {o.lstrip("/") for o in origins if o}, cam
    assert len(origins) >= len(CAMERA_NAMES) + 2
