"""The monitor's JSON-lines logs (``status.jsonl``, ``episodes.jsonl``), bounded: a file past
``max_bytes`` becomes ``NAME.1`` (the one before ``NAME.2``, and so on), and the oldest beyond
``keep`` goes, so a run of any length holds at most ``(keep + 1) * max_bytes`` of each.
``read_lines`` reads a log whole, oldest first."""

from __future__ import annotations

import json
import os
from pathlib import Path

DEFAULT_MAX_MB = 64.0
DEFAULT_KEEP = 4


class RotatingJsonl:
    def __init__(self, path: Path, max_bytes: int = int(DEFAULT_MAX_MB * 1e6), keep: int = DEFAULT_KEEP):
        self.path, self.max_bytes, self.keep = Path(path), int(max_bytes), int(keep)
        self._file = open(self.path, "a", buffering=1)
        self._size = self.path.stat().st_size

    def write(self, line: str) -> None:
        if self._size and self._size + len(line) + 1 > self.max_bytes:
            self._rotate()
        self._file.write(line + "\n")
        self._size += len(line) + 1

    def _rotate(self) -> None:
        self._file.close()
        for k in range(self.keep, 0, -1):
            older = rotated(self.path, k)
            if older.exists():
                if k == self.keep:
                    older.unlink()
                else:
                    os.replace(older, rotated(self.path, k + 1))
        if self.keep:
            os.replace(self.path, rotated(self.path, 1))
        else:
            self.path.unlink()
        self._file = open(self.path, "a", buffering=1)
        self._size = 0

    def close(self) -> None:
        self._file.close()


def rotated(path: Path, k: int) -> Path:
    return path.with_name(f"{path.name}.{k}")


def read_lines(path: Path) -> list[dict]:
    """Every record of a log and of its rotated files, oldest first (unreadable lines skipped)."""
    path = Path(path)
    older = sorted((p for p in path.parent.glob(path.name + ".*") if p.suffix[1:].isdigit()),
                   key=lambda p: -int(p.suffix[1:]))          # NAME.4, NAME.3, ... NAME.1
    out = []
    for file in older + ([path] if path.is_file() else []):
        for line in file.read_text().splitlines():
            if line.strip():
                try:
                    out.append(json.loads(line))
                except ValueError:
                    pass      # a line cut short by a kill
    return out
