"""Writing frames: PNG encoding in a worker pool, each file complete or absent.

OpenCV releases the GIL while it encodes, so a thread pool keeps every core encoding while the
main thread goes on feeding the device. The number of frames waiting is bounded, so host memory
is too. A frame is encoded to memory, written to a temporary name beside its final one and
renamed, so a reader (or a killed run) never sees a truncated PNG. Frames are not fsync'ed one by
one (that would cost more than encoding them): the job makes a batch's frames durable together
(:func:`rfodg_jax.dataset.atomic.sync_filesystem`) before its journal lists them.
"""

from __future__ import annotations

import collections
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from rfodg_jax.core.errors import OutputError
from rfodg_jax.dataset.atomic import write_bytes_atomic


def write_png_atomic(path: Path, image: np.ndarray, compression: int = 1) -> None:
    """RGB (H, W, 3) uint8 or single-channel (H, W) uint16 → PNG at ``path``."""
    img = image[..., ::-1] if image.ndim == 3 else image  # OpenCV wants BGR
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img), [cv2.IMWRITE_PNG_COMPRESSION, int(compression)])
    if not ok:
        raise OutputError(f"OpenCV could not encode {path}")
    try:
        write_bytes_atomic(path, buf.tobytes(), durable=False)
    except OSError as e:
        raise OutputError(f"cannot write frame {path}: {e.strerror or e}") from e


class FrameWriter:
    """Thread pool of PNG writers under ``root``; ``submit`` blocks while ``max_pending`` frames wait."""

    def __init__(self, root, workers: int = 0, compression: int = 1, max_pending: int = 256, on_done=None):
        self.root = Path(root)
        self.compression = compression
        self.pool = ThreadPoolExecutor(max_workers=workers or os.cpu_count() or 1, thread_name_prefix="png")
        self.pending = collections.deque()
        self.max_pending = max_pending
        self.on_done = on_done
        self._dirs = set()

    def submit(self, rel_path: str, image: np.ndarray) -> None:
        path = self.root / rel_path
        if path.parent not in self._dirs:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._dirs.add(path.parent)
        while len(self.pending) >= self.max_pending:
            self._finish_one()
        self.pending.append(self.pool.submit(write_png_atomic, path, image, self.compression))

    def _finish_one(self):
        self.pending.popleft().result()  # re-raises a writer's error here
        if self.on_done:
            self.on_done(1)

    def drain(self) -> None:
        """Wait until every submitted frame is on disk."""
        while self.pending:
            self._finish_one()

    def close(self) -> None:
        for f in self.pending:
            f.cancel()
        self.pool.shutdown(wait=True)
        self.pending.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
