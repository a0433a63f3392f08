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


def test_sam_rows_name_the_users_onnx_files_and_a_missing_one_is_refused_before_any_work(tmp_path):
    from tests.core.tiny_sam_models import build_sam_decoder, build_sam_encoder

    enc = build_sam_encoder(tmp_path / "tiny_encoder.onnx")
    dec = build_sam_decoder(tmp_path / "tiny_decoder.onnx")
    ap = run_benchmark.argparse.Namespace(renderer="embree", viewpoints="frames", segmenter="sam",
                                          sam_encoder=str(enc), sam_decoder=str(dec))
    params = run_benchmark.benchmark_params(["sam-depth", "seeds"], ap)
    assert run_benchmark.mask_source("sam-depth", params) == "SAM (ONNX, tiny_encoder.onnx)"
    assert run_benchmark.mask_source("seeds", params) == "none"
    default = run_benchmark.benchmark_params(["sam-depth"], run_benchmark.argparse.Namespace(
        renderer="embree", viewpoints="frames", segmenter="default", sam_encoder="", sam_decoder=""))
    assert run_benchmark.mask_source("sam-depth", default) == "default segmenter (weights-free)"

    # A missing decoder is named, and nothing is generated into --root.
    root = tmp_path / "bench"
    with pytest.raises(InputError, match="missing.onnx"):
        run_benchmark.main(["--root", str(root), "--out", str(tmp_path / "out"), "--segmenter",
                            "sam", "--sam-encoder", str(enc), "--sam-decoder",
                            str(tmp_path / "missing.onnx")])
    assert not root.exists()
