"""The --all batch folder follows the output-folder rules (issue 13)."""

import os
import shutil

import pytest

from addon.core.errors import InputError
from headless.batch import SUMMARY_NAME, output_problem, run_batch
from test_batch import PARAMS
from tests.core.fixtures_3rscan import make_tiny_3rscan


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    info = make_tiny_3rscan(tmp_path_factory.mktemp("b") / "3rscan")
    return info["root"], info["rescan_id"]


def test_batch_folder_with_a_users_file_refused_then_kept_with_force(tiny, tmp_path):
    root, rid = tiny
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="notes.txt"):
        run_batch(root, [rid], PARAMS, out, progress=lambda line: None)
    assert os.listdir(out) == ["notes.txt"]  # refused before any pair ran
    summary = run_batch(root, [rid], PARAMS, out, progress=lambda line: None, force=True)
    assert summary.totals["done"] == 1
    assert (out / "notes.txt").read_text() == "mine" and output_problem(out / rid, rid) is None
    # A user's file inside a pair folder survives --force too; without it the batch refuses.
    (out / rid / "mine.txt").write_text("x")
    with pytest.raises(InputError):
        run_batch(root, [rid], PARAMS, out, progress=lambda line: None)
    run_batch(root, [rid], PARAMS, out, progress=lambda line: None, force=True)
    assert (out / rid / "mine.txt").read_text() == "x"
    assert sorted(os.listdir(out)) == sorted(["notes.txt", rid, SUMMARY_NAME])


def test_previous_batch_folder_rerun_and_a_file_refused(tiny, tmp_path):
    root, rid = tiny
    out = tmp_path / "out"
    run_batch(root, [rid], PARAMS, out, progress=lambda line: None)
    first = (out / rid / "changes.json").stat().st_mtime_ns
    run_batch(root, [rid], PARAMS, out, progress=lambda line: None)  # ours: no --force needed
    assert (out / rid / "changes.json").stat().st_mtime_ns != first
    shutil.rmtree(out)
    out.write_text("a file")
    with pytest.raises(InputError, match="not a folder"):
        run_batch(root, [rid], PARAMS, out, progress=lambda line: None, force=True)
    assert out.read_text() == "a file"
