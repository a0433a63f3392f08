"""The add-on and the command line compute on the same numbers.

Blender keeps mesh positions as float32; the command line reads them from the file (the
demo's OBJ to float64). Before positions were rounded in the pipeline, that difference of
at most 0.24 um moved vertices across VCCS voxel edges and changed the demo's result by
one object (15 changes from the command line, 16 in Blender).
"""

from dataclasses import replace
from pathlib import Path

import numpy as np

from addon.core.io_3rscan import load_3rscan_pair
from addon.core.pipeline import Detection, DetectParams

DEMO = Path(__file__).resolve().parents[2] / "assets" / "demo"
RESCAN = "e25ba4c4-b70f-7fb9-532a-9b4f0cd51606"


def as_blender_holds_it(scan):
    return replace(scan, vertices=scan.vertices.astype(np.float32).astype(np.float64))


def test_float64_and_float32_positions_give_one_result():
    pair = load_3rscan_pair(DEMO, RESCAN)
    file_vertices = pair.reference.vertices.copy()
    blender = [as_blender_holds_it(s) for s in (pair.reference, pair.rescan)]
    assert not np.array_equal(blender[0].vertices, file_vertices)  # the case is real
    params = DetectParams(renderer="embree")
    a = Detection(pair.reference, pair.rescan, params).run()
    b = Detection(*blender, params).run()
    assert np.array_equal(pair.reference.vertices, file_vertices)  # the input is untouched
    assert len(a.objects) == len(b.objects) > 5
    for oa, ob in zip(a.objects, b.objects):
        assert (oa.scan, oa.type) == (ob.scan, ob.type)
        assert np.array_equal(oa.vertex_indices, ob.vertex_indices)
