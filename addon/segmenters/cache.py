"""Label maps cached on disk, one ``.npz`` per (image content, segmenter, parameters).

A rerun with other optimisation settings finds every mask already computed. The key is
the sha1 of the image bytes, its shape and dtype, the segmenter's name and its
``params`` (JSON, sorted keys), so changing any segmenter setting or any pixel misses.
Files are written to a temporary name in the same folder and moved into place with
``os.replace``, so a crash or a parallel run never leaves a half-written entry under
a valid name. An unreadable entry is recomputed and rewritten.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from ..core.errors import InputError

log = logging.getLogger(__name__)


class MaskCache:
    """``get(segmenter, image)``: the segmenter's label map for ``image``, from disk when
    it was computed before. ``hits`` and ``misses`` count lookups."""

    def __init__(self, folder):
        self.folder = Path(folder)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise InputError(self.folder, f"cannot create the mask cache folder ({e.strerror})") from None
        self.hits = 0
        self.misses = 0

    @staticmethod
    def key(segmenter, image: np.ndarray, seeds: "np.ndarray | None" = None) -> str:
        """40 hex digits naming the label map of ``image`` under ``segmenter`` (and, for a
        seed-prompted segmenter, the (H, W) bool ``seeds`` it was prompted at)."""
        image = np.ascontiguousarray(image)
        meta = {
            "segmenter": segmenter.name,
            "params": segmenter.params,
            "shape": list(image.shape),
            "dtype": image.dtype.str,
        }
        h = hashlib.sha1(json.dumps(meta, sort_keys=True).encode())
        h.update(memoryview(image).cast("B"))
        if seeds is not None:
            h.update(b"seeds")
            h.update(np.packbits(np.asarray(seeds, dtype=bool)).tobytes())
        return h.hexdigest()

    def path(self, key: str) -> Path:
        return self.folder / f"{key}.npz"

    def get(self, segmenter, image: np.ndarray, seeds: "np.ndarray | None" = None) -> np.ndarray:
        """(H, W) int32 label map of ``image``; computed and stored on a miss. ``seeds`` goes
        to segmenters that take them (``wants_seeds``) and into the key."""
        path = self.path(self.key(segmenter, image, seeds))
        labels = self._load(path, image.shape[:2])
        if labels is not None:
            self.hits += 1
            return labels
        self.misses += 1
        labels = segmenter.segment(image, seeds) if seeds is not None else segmenter.segment(image)
        self._store(path, labels)
        return labels

    @staticmethod
    def _load(path: Path, shape) -> "np.ndarray | None":
        if not path.is_file():
            return None
        try:
            with np.load(path) as z:
                labels = z["labels"]
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
            log.warning("mask cache entry %s is unreadable (%s); recomputing", path, e)
            return None
        if labels.shape != tuple(shape) or labels.dtype != np.int32:
            log.warning(
                "mask cache entry %s holds a %s %s map, expected %s int32; recomputing",
                path,
                labels.shape,
                labels.dtype,
                tuple(shape),
            )
            return None
        return labels

    def _store(self, path: Path, labels: np.ndarray) -> None:
        fd, tmp = tempfile.mkstemp(dir=self.folder, prefix=".tmp-", suffix=".npz")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez_compressed(f, labels=np.asarray(labels, dtype=np.int32))
            os.replace(tmp, path)
        except OSError as e:
            # A full disk must not stop a detection run: the map is still returned.
            log.warning("could not write mask cache entry %s (%s)", path, e)
            if os.path.exists(tmp):
                os.remove(tmp)
