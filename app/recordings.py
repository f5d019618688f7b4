"""The recordings folder: names for new ``.rrd`` files and safe lookup of existing ones (nothing outside it)."""
from __future__ import annotations

import re
import time
from pathlib import Path

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,150}\.rrd$")


class RecordingNotFound(FileNotFoundError):
    def __str__(self) -> str:
        return str(self.args[0])


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-.") or "scene"


class RecordingStore:
    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder).resolve()
        self.folder.mkdir(parents=True, exist_ok=True)

    def new_path(self, scene_name: str, start: int, stop: int) -> Path:
        """A fresh file name ``<scene>_<start>-<stop>_<time>.rrd`` in the folder."""
        stamp = time.strftime("%Y%m%d-%H%M%S")
        base = f"{_slug(scene_name)}_{start}-{stop}_{stamp}"
        path, k = self.folder / f"{base}.rrd", 1
        while path.exists():
            path, k = self.folder / f"{base}_{k}.rrd", k + 1
        return path

    def resolve(self, name: str) -> Path:
        """The file called ``name`` directly inside the folder; raises :class:`RecordingNotFound` for anything else
        (other folders, links out, temp files, missing files)."""
        if not NAME_RE.match(name):
            raise RecordingNotFound(f"no recording named {name!r}")
        path = (self.folder / name).resolve()
        if path.parent != self.folder or not path.is_file():
            raise RecordingNotFound(f"no recording named {name!r}")
        return path

    def list(self) -> list[Path]:
        return sorted(p for p in self.folder.glob("*.rrd")
                      if p.is_file() and not p.is_symlink() and NAME_RE.match(p.name))
