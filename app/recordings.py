"""The recordings folder: names for new ``.rrd`` files and safe lookup of existing ones (nothing outside it)."""
from __future__ import annotations

import re
import stat
import time
from pathlib import Path

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,150}\.rrd$")


class RecordingNotFound(FileNotFoundError):
    def __str__(self) -> str:
        return str(self.args[0])


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-.") or "scene"


STALE_TEMP_S = 3600.0
"""A ``<name>.rrd.<random>.tmp`` file older than this is the leftover of a killed writer (a recording is written
in seconds) and is removed when the store opens."""


class RecordingStore:
    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder).resolve()
        self.folder.mkdir(parents=True, exist_ok=True)
        self.removed_temps = self.remove_stale_temps()

    def remove_stale_temps(self, max_age_s: float = STALE_TEMP_S) -> list[str]:
        """Delete temp files of killed writers (regular files only, never through a link); returns their names."""
        now, removed = time.time(), []
        for p in self.folder.glob("*.rrd.*.tmp"):
            try:
                if p.is_symlink() or not p.is_file() or now - p.stat().st_mtime < max_age_s:
                    continue
                p.unlink()
                removed.append(p.name)
            except OSError:
                continue
        return removed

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
        if path.parent != self.folder or not self._own(path):
            raise RecordingNotFound(f"no recording named {name!r}")
        return path

    @staticmethod
    def _own(path: Path) -> bool:
        """A regular file that is not a link; a hard link (a second name of a file that may live outside the
        folder) is not served either: the studio writes every recording under one name only."""
        try:
            st = path.lstat()
        except OSError:
            return False
        return stat.S_ISREG(st.st_mode) and st.st_nlink == 1

    def list(self) -> list[Path]:
        return sorted(p for p in self.folder.glob("*.rrd") if NAME_RE.match(p.name) and self._own(p))
