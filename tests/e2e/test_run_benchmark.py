"""The benchmark driver never overwrites a folder that holds something else."""

import json

import pytest

from addon.core.errors import InputError
from headless import run_benchmark


def test_a_root_with_another_set_or_other_files_is_refused(tmp_path):
    other = tmp_path / "other_set"
    other.mkdir()
    stamp = {"seed": 0, "pairs": 12, "realism": "sensor", "generator": run_benchmark.generator_version("sensor")}
    (other / "benchmark_truth.json").write_text(json.dumps(stamp))
    with pytest.raises(InputError, match="--pairs 12 --seed 0 --realism sensor"):
        run_benchmark.generate(other, pairs=6, seed=0, realism="sensor")
    run_benchmark.generate(other, pairs=12, seed=0, realism="sensor")  # the same set: kept
    assert json.loads((other / "benchmark_truth.json").read_text()) == stamp

    (other / "benchmark_truth.json").write_text(json.dumps(dict(stamp, generator="someone else's")))
    with pytest.raises(InputError, match="someone else's"):
        run_benchmark.generate(other, pairs=12, seed=0, realism="sensor")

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
    ap = run_benchmark.argparse.Namespace(
        renderer="embree", viewpoints="frames", segmenter="sam", sam_encoder=str(enc), sam_decoder=str(dec)
    )
    params = run_benchmark.benchmark_params(["sam-depth", "seeds"], ap)
    assert run_benchmark.mask_source("sam-depth", params) == "SAM (ONNX, tiny_encoder.onnx)"
    assert run_benchmark.mask_source("seeds", params) == "none"
    default = run_benchmark.benchmark_params(
        ["sam-depth"],
        run_benchmark.argparse.Namespace(
            renderer="embree", viewpoints="frames", segmenter="default", sam_encoder="", sam_decoder=""
        ),
    )
    assert run_benchmark.mask_source("sam-depth", default) == "default segmenter (weights-free)"

    # A missing decoder is named, and nothing is generated into --root.
    root = tmp_path / "bench"
    with pytest.raises(InputError, match="missing.onnx"):
        run_benchmark.main(
            [
                "--root",
                str(root),
                "--out",
                str(tmp_path / "out"),
                "--segmenter",
                "sam",
                "--sam-encoder",
                str(enc),
                "--sam-decoder",
                str(tmp_path / "missing.onnx"),
            ]
        )
    assert not root.exists()


def test_a_set_made_by_an_older_generator_is_made_again(tmp_path, monkeypatch):
    root = tmp_path / "set"
    root.mkdir()
    (root / "benchmark_truth.json").write_text(
        json.dumps({"seed": 2, "pairs": 3, "realism": "exact", "generator": "scan-changes synth_rooms v0"})
    )
    (root / "old_scan").mkdir()
    made = []

    def fake_synth(cmd, check):
        out = cmd[cmd.index("--out") + 1]
        made.append(cmd)
        assert not (tmp_path / "set" / "old_scan").exists()  # the stale set is cleared first
        (tmp_path / "set").mkdir(exist_ok=True)
        (tmp_path / "set" / "benchmark_truth.json").write_text(
            json.dumps(
                {"seed": 2, "pairs": 3, "realism": "exact", "generator": run_benchmark.generator_version("exact")}
            )
        )
        assert out == str(root)

    monkeypatch.setattr(run_benchmark.subprocess, "run", fake_synth)
    run_benchmark.generate(root, pairs=3, seed=2, realism="exact")
    assert len(made) == 1 and made[0][made[0].index("--seed") + 1] == "2"
    run_benchmark.generate(root, pairs=3, seed=2, realism="exact")  # current now: kept
    assert len(made) == 1
