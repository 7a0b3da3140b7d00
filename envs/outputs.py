"""Output files written atomically: a reader never sees a half-written JSON, video or folder.

Each writer fills a temporary file beside its destination and renames it into place when complete; on
error or interruption the temporary file is removed and the destination is left as it was.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from types import TracebackType
from typing import Any

import imageio.v2 as imageio
import numpy as np


def temp_beside(path: Path, suffix: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    os.chmod(tmp, 0o644)  # mkstemp's 0600 would survive the rename
    return Path(tmp)


def write_text(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    dest = Path(path)
    tmp = temp_beside(dest, dest.suffix or ".txt")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)


def write_json(path: str | Path, data: Any) -> None:
    """Write ``data`` as indented JSON to ``path`` atomically."""
    write_text(path, json.dumps(data, indent=2) + "\n")


def write_jsonl(path: str | Path, records: list[Any]) -> None:
    """Write ``records`` as JSON Lines (one compact JSON object per line) to ``path`` atomically."""
    write_text(path, "".join(json.dumps(r, separators=(",", ":")) + "\n" for r in records))


class VideoWriter:
    """An H.264 MP4 written frame by frame, moved into place only when closed without error."""

    def __init__(self, path: str | Path, fps: float) -> None:
        self.path = Path(path)
        self._tmp = temp_beside(self.path, ".mp4")
        self._writer = imageio.get_writer(str(self._tmp), format="FFMPEG", fps=fps, codec="libx264", quality=7,
                                          macro_block_size=1, ffmpeg_log_level="error", pixelformat="yuv420p")
        self.frames = 0

    def append(self, frame: np.ndarray) -> None:
        self._writer.append_data(np.ascontiguousarray(frame))
        self.frames += 1

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self._writer.close()
        if exc_type is None and self.frames > 0:
            os.replace(self._tmp, self.path)
        self._tmp.unlink(missing_ok=True)
