"""The recordings folder: names for new ``.rrd`` files, safe lookup and deletion of existing ones (nothing outside
it) and a byte quota for the whole folder."""
from __future__ import annotations

import re
import stat
import time
from pathlib import Path

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,150}\.rrd$")


class RecordingNotFound(FileNotFoundError):
    def __str__(self) -> str:
        return str(self.args[0])


def _cut(text: str, limit: int = 200) -> str:
    return text if len(text) <= limit else text[:limit] + f"... ({len(text)} chars)"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-.") or "scene"


DEFAULT_QUOTA_BYTES = 1 << 30
"""Default byte quota of the recordings folder (``beverse serve --recordings-quota-mb``, 1024 MiB: some 55
recordings of a 40-keyframe scene at ~18.5 MiB each, measured with the depth tab and legends logged)."""


class QuotaExceeded(OSError):
    """The recordings folder holds its quota of bytes (the API answers 507)."""

    def __str__(self) -> str:
        return str(self.args[0])


STALE_TEMP_S = 3600.0
"""A ``<name>.rrd.<random>.tmp`` file older than this is the leftover of a killed writer (a recording is written
in seconds) and is removed when the store opens."""


class RecordingStore:
    def __init__(self, folder: str | Path, quota_bytes: int = DEFAULT_QUOTA_BYTES) -> None:
        if quota_bytes <= 0:
            raise ValueError("the recordings quota must be positive")
        self.folder = Path(folder).resolve()
        self.folder.mkdir(parents=True, exist_ok=True)
        self.quota_bytes = int(quota_bytes)
        self.removed_temps = self.remove_stale_temps()

    def used_bytes(self) -> int:
        """Bytes of every regular file directly in the folder (recordings, temp files of writers, anything else:
        the quota bounds the disk the folder takes)."""
        total = 0
        for p in self.folder.iterdir():
            try:
                st = p.lstat()
            except OSError:
                continue
            if stat.S_ISREG(st.st_mode):
                total += st.st_size
        return total

    def check_quota(self) -> None:
        """Raise :class:`QuotaExceeded` when the folder already holds its quota."""
        used = self.used_bytes()
        if used >= self.quota_bytes:
            raise QuotaExceeded(f"the recordings folder holds {used / 2 ** 20:.1f} MiB, its quota is "
                                f"{self.quota_bytes / 2 ** 20:.1f} MiB: delete recordings "
                                f"(DELETE /api/recordings/NAME) or raise --recordings-quota-mb")

    def admit(self, path: Path) -> None:
        """After writing ``path``: if the folder is now over its quota, remove ``path`` and raise
        :class:`QuotaExceeded` (the quota is never exceeded by more than the temp file of a running write)."""
        used = self.used_bytes()
        if used > self.quota_bytes:
            size = path.stat().st_size if path.exists() else 0
            path.unlink(missing_ok=True)
            raise QuotaExceeded(f"the recording ({size / 2 ** 20:.1f} MiB) would take the recordings folder to "
                                f"{used / 2 ** 20:.1f} MiB, over its quota of {self.quota_bytes / 2 ** 20:.1f} MiB; "
                                f"it was not kept: delete recordings or raise --recordings-quota-mb")

    def delete(self, name: str) -> None:
        """Remove the recording called ``name`` (same lookup rules as :meth:`resolve`)."""
        path = self.resolve(name)
        try:
            path.unlink()
        except FileNotFoundError:
            raise RecordingNotFound(f"no recording named {_cut(name)!r}") from None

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
            raise RecordingNotFound(f"no recording named {_cut(name)!r}")
        path = (self.folder / name).resolve()
        if path.parent != self.folder or not self._own(path):
            raise RecordingNotFound(f"no recording named {_cut(name)!r}")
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
