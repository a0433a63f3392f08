"""The oracle-mask diagnostic: ground-truth instances in place of a segmenter's masks."""

import numpy as np
import pytest

from headless.benchmark.oracle import oracle_labels, supervoxel_instances


def test_each_supervoxel_takes_the_instance_most_of_its_vertices_carry():
    sv = np.array([0, 0, 0, 1, 1, 2, -1, 1, 2])
    inst = np.array([5, 5, 7, 3, 9, 4, 8, 9, 6])
    # sv 0: 5,5,7 -> 5; sv 1: 3,9,9 -> 9; sv 2: 4,6 tie -> smaller id 4; sv 3: no vertex
    assert supervoxel_instances(sv, inst, 4).tolist() == [5, 9, 4, -1]


def test_oracle_labels_keep_which_supervoxels_each_image_labels():
    sv_inst = np.array([5, 9, 4, 5])
    per_image = [np.array([0, 0, -1, 3]), np.array([-1, 2, 2, -1])]
    out = oracle_labels(per_image, sv_inst)
    assert out[0].tolist() == [5, 9, -1, 5]  # sv 0 and 1 shared a mask; not any more
    assert out[1].tolist() == [-1, 9, 4, -1]


def test_mismatched_shapes_are_refused():
    with pytest.raises(ValueError):
        supervoxel_instances(np.zeros(3, int), np.zeros(4, int), 1)
