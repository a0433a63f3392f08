"""Label maps cached on disk per image content + segmenter + parameters."""

import logging
import os

import numpy as np
import pytest

from addon.core.errors import InputError
from addon.segmenters.cache import MaskCache
from addon.segmenters.default import DefaultSegmenter


class Counting(DefaultSegmenter):
    """The default segmenter, counting how often it really segments."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.calls = 0

    def segment(self, image):
        self.calls += 1
        return super().segment(image)


def scene(seed=0, shift=0):
    rng = np.random.default_rng(seed)
    img = np.full((60, 80, 3), 120, np.uint8) + rng.integers(0, 6, (60, 80, 3), dtype=np.uint8)
    img[10 + shift : 30 + shift, 20:50] = (200, 40, 40)
    return img


def test_second_lookup_reads_the_disk_and_gives_the_same_map(tmp_path):
    seg, img = Counting(), scene()
    cache = MaskCache(tmp_path / "masks")
    first = cache.get(seg, img)
    assert seg.calls == 1 and cache.misses == 1 and cache.hits == 0
    files = list((tmp_path / "masks").iterdir())
    assert [f.name for f in files] == [cache.key(seg, img) + ".npz"]  # no temporary left over
    # A new run (new cache object, e.g. other optimisation settings) segments nothing again.
    again = MaskCache(tmp_path / "masks")
    second = again.get(seg, img.copy())
    assert seg.calls == 1 and again.hits == 1
    assert second.dtype == np.int32 and np.array_equal(first, second)
    assert np.array_equal(first, seg.segment(img))


def test_key_covers_pixels_shape_dtype_name_and_params(tmp_path):
    seg, img = Counting(), scene()
    k = MaskCache.key(seg, img)
    assert len(k) == 40 and k == MaskCache.key(seg, img.copy())
    assert MaskCache.key(seg, scene(shift=1)) != k  # other pixels
    flat = img.reshape(30, 160, 3)
    assert MaskCache.key(seg, flat) != k  # same bytes, other shape
    depth = np.zeros((60, 80), np.float32)
    assert MaskCache.key(seg, depth) != MaskCache.key(seg, depth.astype(np.float64))  # dtype
    assert MaskCache.key(Counting(color={"scale": 300.0}), img) != k  # other parameters

    class Renamed(Counting):
        name = "other"

    assert MaskCache.key(Renamed(), img) != k  # other segmenter
    cache = MaskCache(tmp_path)
    cache.get(seg, img)
    cache.get(Counting(color={"scale": 300.0}), img)
    assert cache.misses == 2 and len(list(tmp_path.glob("*.npz"))) == 2


def test_unreadable_or_wrong_entries_are_recomputed(tmp_path, caplog):
    seg, img = Counting(), scene()
    cache = MaskCache(tmp_path)
    good = cache.get(seg, img)
    path = cache.path(cache.key(seg, img))
    path.write_bytes(b"not an npz file")
    with caplog.at_level(logging.WARNING):
        assert np.array_equal(cache.get(seg, img), good)
    assert seg.calls == 2 and "unreadable" in caplog.text
    np.savez_compressed(path, labels=np.zeros((5, 5), np.int32))  # wrong shape
    assert np.array_equal(cache.get(seg, img), good) and seg.calls == 3
    assert np.array_equal(cache.get(seg, img), good) and seg.calls == 3  # rewritten: now a hit


def test_failed_write_keeps_the_result_and_leaves_no_temporary(tmp_path, monkeypatch, caplog):
    seg, img = Counting(), scene()
    cache = MaskCache(tmp_path)

    def full_disk(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", full_disk)
    with caplog.at_level(logging.WARNING):
        lab = cache.get(seg, img)
    assert lab.shape == (60, 80) and "could not write" in caplog.text
    assert list(tmp_path.iterdir()) == []


def test_cache_folder_that_cannot_be_created(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(InputError) as e:
        MaskCache(blocker / "masks")
    assert str(blocker / "masks") in str(e.value) and "cannot create" in str(e.value)
