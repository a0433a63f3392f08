"""Property tests of the input readers: for ANY bytes a reader returns a valid value or
raises InputError -- never another exception, never more than 5 s, never a huge
allocation. The inputs, checks and limits live in ``tests/fuzz.py`` (shared with the
long runs); here each reader gets a few hundred deterministic examples, and the harness
itself is tested, so a toothless check would show.
"""

from __future__ import annotations

import time
from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from addon.core.errors import InputError
from addon.core.io_mesh import read_mesh
from addon.core.scan import Frames, Intrinsics, Scan
from tests import fuzz

# Readers cast NaN or overflowing numbers on the way to an InputError or a valid value;
# numpy's RuntimeWarnings about those casts are expected here.
pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

FAST = settings(
    deadline=None,
    database=None,
    derandomize=True,
    print_blob=False,
    suppress_health_check=[
        HealthCheck.too_slow,
        HealthCheck.data_too_large,
        HealthCheck.filter_too_much,
        HealthCheck.large_base_example,
    ],
)


@pytest.fixture(autouse=True, scope="module")
def capped_memory():
    """A reader that really allocates gigabytes fails with MemoryError, not the machine."""
    with fuzz.address_space_cap():
        yield


def check_reader(name: str, examples: int, min_share: float = 0.02) -> Counter:
    """Run reader ``name`` on ``examples`` generated inputs; every one must hold the
    property, and both loads and InputErrors must be common (the inputs explore both).

    ``min_share`` checks exploration, not the reader: which inputs Hypothesis draws shifts
    with the tests run before (derandomised, its draws still depend on shared state). The
    sequence readers loaded 3-4 % of 300 mutated sequences after the other core tests and
    9 % alone, so 5 % failed depending on the order; 2 % still catches a strategy that
    stopped producing loadable inputs."""
    target = fuzz.TARGETS[name]
    seen = Counter()

    @settings(FAST, max_examples=examples)
    @given(target.strategy())
    def holds(tree):
        seen[fuzz.run_case(target, tree).status] += 1

    holds()
    total = sum(seen.values())
    assert total >= examples // 2, f"{name}: only {total} inputs were tried"
    for status in ("ok", "input_error"):
        assert seen[status] >= min_share * total, f"{name}: only {seen[status]} of {total} inputs gave {status}"
    return seen


# ----------------------------------------------------------------------------- the readers


def test_ply_reader_holds_on_mutated_files():
    check_reader("ply", 400)


def test_obj_reader_holds_on_mutated_files():
    check_reader("obj", 400)


def test_info_txt_reader_holds_on_mutated_sequences():
    check_reader("info", 300)


def test_pose_reader_holds_on_mutated_sequences():
    check_reader("pose", 300)


def test_3rscan_index_readers_hold_on_mutated_json():
    check_reader("3rscan", 200)


def test_frames_json_reader_holds_on_mutated_json():
    check_reader("frames", 300)


def test_transform_reader_holds_on_mutated_files():
    check_reader("transform", 300)


# ----------------------------------------------------------------------------- clean inputs load exactly


@settings(FAST, max_examples=150)
@given(fuzz.ply_documents(clean=True))
def test_clean_ply_files_load_with_the_written_numbers(tmp_path_factory, document):
    data, (vertices, triangles) = document
    path = tmp_path_factory.mktemp("ply") / "m.ply"
    path.write_bytes(data)
    scan = read_mesh(path)
    assert np.array_equal(scan.vertices, vertices)
    assert np.array_equal(scan.faces, triangles)


@settings(FAST, max_examples=150)
@given(fuzz.obj_trees(clean=True))
def test_clean_obj_files_load_with_the_written_vertices(tmp_path_factory, document):
    tree, vertices = document
    root = tmp_path_factory.mktemp("obj")
    fuzz.write_tree(root, tree)
    scan = read_mesh(root / "mesh.obj")
    assert np.array_equal(scan.vertices, vertices)  # written by repr: exact
    fuzz.check_scan(scan)


# ----------------------------------------------------------------------------- the harness has teeth


def _target(run):
    return fuzz.Target("probe", "probe.txt", run, lambda t: None)


def _parse_int(root):
    return int((root / "probe.txt").read_text())  # ValueError on junk: an unexpected exception


def test_an_unexpected_exception_is_a_crash_naming_the_function():
    with pytest.raises(fuzz.Failure) as info:
        fuzz.run_case(_target(_parse_int), {"probe.txt": b"junk"})
    assert info.value.kind == "crash"
    assert info.value.signature.startswith("crash:ValueError@_parse_int:")
    assert info.value.slug == "ValueError-_parse_int"


def test_an_input_error_is_an_answer_but_must_be_one_line():
    def reject(root):
        calls = {}
        fuzz._attempt(calls, "reader", _raise, InputError(root / "probe.txt", "bad header"))
        return fuzz.Outcome("input_error", calls)

    outcome = fuzz.run_case(_target(reject), {"probe.txt": b""})
    assert outcome.status == "input_error" and outcome.calls["reader"].endswith("probe.txt: bad header")

    class MultiLine(InputError):  # InputError itself escapes line breaks; a subclass might not
        def __str__(self):
            return "probe.txt: line 3: 'v 1\r'\nmore"

    def reject_badly(root):
        fuzz._attempt({}, "reader", _raise, MultiLine(root / "probe.txt", "line 3"))

    with pytest.raises(fuzz.Failure) as info:
        fuzz.run_case(_target(reject_badly), {"probe.txt": b""})
    assert info.value.signature == "invalid:inputerror.one-line"


def _raise(exc):
    raise exc


def test_a_slow_reader_is_a_hang_and_is_stopped():
    start = time.perf_counter()
    with pytest.raises(fuzz.Failure) as info:
        fuzz.run_case(_target(lambda root: time.sleep(30)), {"probe.txt": b""}, time_limit=0.3)
    assert info.value.kind == "hang"
    assert time.perf_counter() - start < 3.0


def test_a_huge_allocation_is_a_failure_even_when_never_touched():
    # 1 GiB of zeros costs no RAM (lazy pages) but is exactly what a lying header causes.
    with pytest.raises(fuzz.Failure) as info:
        fuzz.run_case(_target(lambda root: np.zeros(1 << 27)), {"probe.txt": b""})
    assert info.value.kind == "memory" and "1024 MiB" in info.value.detail


def test_value_checks_reject_broken_values():
    good = Scan("s", np.zeros((3, 3)), np.array([[0, 1, 2]]), np.full((3, 3), 0.5))
    fuzz.check_scan(good)
    cases = {
        "scan.colors-finite": Scan("s", np.zeros((3, 3)), np.zeros((0, 3)), np.full((3, 3), np.nan)),
        "scan.colors-range": Scan("s", np.zeros((3, 3)), np.zeros((0, 3)), np.full((3, 3), 1.5)),
        "scan.faces-range": Scan("s", np.zeros((3, 3)), np.array([[0, 1, 3]]), np.full((3, 3), 0.5)),
        "scan.vertices-finite": Scan("s", np.full((3, 3), np.inf), np.zeros((0, 3)), np.full((3, 3), 0.5)),
        "scan.empty": Scan("s", np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3))),
    }
    for key, scan in cases.items():
        with pytest.raises(fuzz.InvalidValue) as info:
            fuzz.check_scan(scan)
        assert info.value.key == key

    intr = Intrinsics(fx=10.0, fy=10.0, cx=1.0, cy=1.0, width=4, height=3)
    fuzz.check_frames(Frames(intrinsics=intr, poses=np.eye(4)[None]))
    bad_frames = {
        "frames.poses-rigid": Frames(intrinsics=intr, poses=np.diag([2.0, 1, 1, 1])[None]),
        "frames.intrinsics.finite": Frames(intrinsics=Intrinsics(10.0, 10.0, np.nan, 1.0, 4, 3), poses=np.eye(4)[None]),
        "frames.intrinsics.size": Frames(intrinsics=Intrinsics(10.0, 10.0, 1.0, 1.0, 10**9, 3), poses=np.eye(4)[None]),
        "frames.depth-shift": Frames(intrinsics=intr, poses=np.eye(4)[None], depth_shift=0.0),
        "frames.color-files": Frames(intrinsics=intr, poses=np.eye(4)[None], color_paths=["/no/such.jpg"]),
    }
    for key, frames in bad_frames.items():
        with pytest.raises(fuzz.InvalidValue) as info:
            fuzz.check_frames(frames)
        assert info.value.key == key
    with pytest.raises(fuzz.InvalidValue):
        fuzz.check_transform(np.diag([1.0, 1, -1, 1]))  # a reflection is not a rigid motion
    with pytest.raises(fuzz.InvalidValue):
        fuzz.check_index([{"reference": 5, "scans": []}])


def test_mutations_reach_the_tricky_edits():
    """The mutator's edits, seen over a deterministic run: truncation, a number token
    swapped for an interesting one, and untouched inputs all happen."""
    base = b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n"
    seen = Counter()

    @settings(FAST, max_examples=300)
    @given(fuzz.mutated(base, fuzz.PLY_LINES))
    def edits(data):
        seen["same"] += data == base
        seen["shorter"] += len(data) < len(base) and base.startswith(data)
        seen["count-swapped"] += data.startswith(base[:30]) and b"element vertex 3\n" not in data
        seen["huge-count"] += any(t in data for t in (b"4294967296", b"99999999999999999999", b"1000000000"))

    edits()
    assert all(seen[k] >= 3 for k in ("same", "shorter", "count-swapped", "huge-count")), seen


def test_cases_round_trip_through_the_corpus_format(tmp_path):
    target = fuzz.TARGETS["transform"]
    single = {"transform.json": b"[1]"}
    assert target.load_case(target.save_case(single, "found-a", tmp_path)) == single
    assert (tmp_path / "found-a.json").is_file()  # one entry file: stored as a file
    several = {"sequence/_info.txt": b"m_colorWidth = 4\n", "sequence/frame-000000.pose.txt/": None}
    path = fuzz.TARGETS["info"].save_case(several, "found-b", tmp_path)
    assert path.is_dir() and fuzz.TARGETS["info"].load_case(path) == several


def test_the_long_run_saves_each_new_bug_once_and_shrunk(tmp_path):
    """A planted bug (a crash on any input holding 'x'): the driver finds it, saves the
    shrunk input once, and goes on to the end of its budget."""

    def reader(root):
        if b"x" in (root / "probe.txt").read_bytes():
            raise KeyError("planted")
        return fuzz.Outcome("ok")

    probe = fuzz.Target(
        "probe", "probe.txt", reader, lambda t: st.binary(min_size=1, max_size=20).map(lambda b: {"probe.txt": b})
    )
    result = fuzz.fuzz(probe, examples=300, seconds=None, seed=1, corpus=tmp_path, chunk=100)
    saved = sorted((tmp_path / "probe").iterdir())
    assert [p.name.split("-")[:3] for p in saved] == [["found", "KeyError", "reader"]]
    assert saved[0].read_bytes() == b"x"
    assert list(result["new"]) == [sig for sig in result["known"]]
    assert result["examples"] >= 300 and result["ok"] > 0 and result["failures"] >= 1
