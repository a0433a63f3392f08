"""The pipeline's public stage API (issue 27, Build 4): ``Detection.changed(method)``
and ``objects()`` repeat what ``steps()`` did, so that sweeps
(headless/tune.py) re-run the later stages without private methods."""

import numpy as np

from addon.core.pipeline import Detection, DetectParams
from scenes import changing_room


def _summary(result):
    return [(o.scan, o.type, o.vertex_indices.tolist(), o.score, o.listed) for o in result.objects]


def test_changed_and_objects_repeat_the_run():
    room = changing_room()
    methods = ["sam-depth", "photo", "seeds"]
    params = DetectParams(renderer="embree", width=64, max_views=4)
    run = Detection(room["reference"], room["rescan"], params, methods=methods)
    run.run()
    assert any(run.results[m].objects for m in methods)
    for m in methods:
        changed = run.changed(m)
        assert set(changed) == {"reference", "rescan"}
        res = run.objects()
        assert _summary(res) == _summary(run.results[m]), m
        for name in changed:
            assert np.array_equal(res.labels[name], run.results[m].labels[name])
