"""A short round of the output-folder fuzzer (tests/fuzz_outputs.py): hostile manifests,
the user's files, symlinks, edited results, full disks, Ctrl-C and crashes mid-commit."""

import fuzz_outputs


def test_no_file_of_the_users_is_ever_lost():
    counts = fuzz_outputs.run(examples=200, seed=29)
    # Every outcome was exercised: written, refused, interrupted, crashed mid-commit.
    assert set(counts) == {"ok", "refused", "interrupted", "crashed"}, counts
    assert sum(counts.values()) == 200
