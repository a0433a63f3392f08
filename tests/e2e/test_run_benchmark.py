"""The benchmark driver never overwrites a folder that holds something else."""
import json

import pytest

from addon.core.errors import InputError
from headless import run_benchmark


def test_a_root_with_another_set_or_other_files_is_refused(tmp_path):
    other = tmp_path / "other_set"
    other.mkdir()
    stamp = {"seed": 0, "pairs": 12, "realism": "sensor"}
    (other / "benchmark_truth.json").write_text(json.dumps(stamp))
    with pytest.raises(InputError, match="--pairs 12 --seed 0 --realism sensor"):
        run_benchmark.generate(other, pairs=6, seed=0, realism="sensor")
    run_benchmark.generate(other, pairs=12, seed=0, realism="sensor")  # the same set: kept
    assert json.loads((other / "benchmark_truth.json").read_text()) == stamp

    users = tmp_path / "users"
    users.mkdir()
    (users / "scan.ply").write_text("mine")
    with pytest.raises(InputError, match="not empty"):
        run_benchmark.generate(users, pairs=1, seed=0)
    assert (users / "scan.ply").read_text() == "mine"
