"""Replays the fuzz corpus (``tests/core/fuzz_corpus/<reader>/``): every case either
loads into a valid value or raises InputError. ``valid-*`` seeds must load,
``broken-*`` seeds must raise InputError, ``found-*`` cases (inputs the fuzzer once
broke a reader with) may do either, but nothing else.
"""

from __future__ import annotations

import pytest

from tests import fuzz

# Some cases reach an InputError through numpy casts of NaN or overflowing numbers.
pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

CASES = [
    (name, path)
    for name in sorted(fuzz.TARGETS)
    if (fuzz.CORPUS / name).is_dir()
    for path in sorted((fuzz.CORPUS / name).iterdir())
    if not path.name.startswith(".")
]


@pytest.fixture(autouse=True, scope="module")
def capped_memory():
    with fuzz.address_space_cap():
        yield


@pytest.mark.parametrize("reader,case", CASES, ids=[f"{r}/{p.name}" for r, p in CASES])
def test_corpus_case_loads_or_raises_input_error(reader, case):
    target = fuzz.TARGETS[reader]
    outcome = fuzz.run_case(target, target.load_case(case))  # raises fuzz.Failure otherwise
    want = fuzz.expected_status(case)
    if want is not None:
        assert outcome.status == want, outcome.calls


def test_every_reader_has_valid_and_broken_seeds_and_the_corpus_is_small():
    size = 0
    for name in fuzz.TARGETS:
        names = [p.name for r, p in CASES if r == name]
        assert sum(n.startswith("valid-") for n in names) >= 2, name
        assert sum(n.startswith("broken-") for n in names) >= 5, name
    for path in fuzz.CORPUS.rglob("*"):
        if path.is_file():
            size += path.stat().st_size
    assert size < 2 << 20, f"the corpus holds {size} bytes"


def test_seed_cases_on_disk_are_current():
    """The seeds on disk are what ``python tests/fuzz.py --write-seeds`` writes."""
    for reader, cases in fuzz.seed_cases().items():
        target = fuzz.TARGETS[reader]
        on_disk = {
            p.name.split(".")[0]: target.load_case(p)
            for p in (fuzz.CORPUS / reader).iterdir()
            if p.name.startswith(("valid-", "broken-"))
        }
        assert sorted(on_disk) == sorted(cases), reader
        for name, tree in cases.items():
            assert on_disk[name] == tree, f"{reader}/{name} differs from seed_cases(): run --write-seeds"
