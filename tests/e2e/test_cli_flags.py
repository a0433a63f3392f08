"""Every flag does what it says (issue 13): booleans, validation before work, --max-views,
output folders the CLI refuses."""

import dataclasses
import json
import os
import time

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from addon.core.errors import InputError
from addon.core.params import specs
from addon.core.pipeline import Detection, DetectParams
from headless.run import build_parser, params_from_args
from test_cli import generic_pair, pair_flags, run_cli  # noqa: F401  (the fixture)

# Every field with choices (the metadata's), so the round trip never feeds argparse a
# value its choices refuse.
CHOICES = {name: s.choices for name, s in specs().items() if s.choices}
PAIR = ["--reference", "a.ply", "--rescan-mesh", "b.ply", "--out", "x"]


def value_of(field):
    if field.name in CHOICES:
        return st.sampled_from(CHOICES[field.name])
    t = type(field.default)
    if t is bool:
        return st.booleans()
    if t is int:
        return st.integers(-(10**9), 10**9)
    if t is float:
        return st.floats(allow_nan=False, allow_infinity=False)
    return st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\0"), max_size=20)


FIELDS = dataclasses.fields(DetectParams)


@settings(max_examples=200, deadline=None)
@given(st.fixed_dictionaries({f.name: value_of(f) for f in FIELDS}))
def test_every_detect_param_round_trips_through_the_cli(values):
    argv = ["detect", *PAIR]
    for name, v in values.items():
        flag = "--" + name.replace("_", "-")
        if isinstance(v, bool):
            argv.append(flag if v else "--no-" + flag[2:])
        else:
            argv.append(f"{flag}={v!r}" if isinstance(v, float) else f"{flag}={v}")
    args = build_parser().parse_args(argv)
    got = {f.name: getattr(args, f.name) for f in FIELDS}
    assert got == values
    assert {type(v) for v in got.values()} == {type(v) for v in values.values()}


def test_help_shows_every_fields_choices_and_range():
    """``--sam-mode`` and ``--mask-weight`` list their choices; ranges are in the help."""
    parser = build_parser()
    sub = parser._subparsers._group_actions[0].choices["detect"]
    actions = {a.dest: a for a in sub._actions}
    for name, s in specs().items():
        a = actions[name]
        assert a.help and s.help in a.help.replace("%%", "%"), name
        if s.choices:
            assert tuple(a.choices) == s.choices, name
        if s.range_text():
            assert s.range_text() in a.help, name
    text = sub.format_help()
    assert "--sam-mode {amg,seeds}" in text and "--mask-weight {any,fraction,majority}" in text


def test_boolean_flags_both_ways_and_no_bool_from_text():
    parse = lambda *a: build_parser().parse_args(["detect", *PAIR, *a])  # noqa: E731
    assert parse().pair_moves is True and parse().refine_alignment is True
    assert parse("--no-pair-moves").pair_moves is False
    assert parse("--no-refine-alignment").refine_alignment is False
    assert parse("--no-pair-moves", "--pair-moves").pair_moves is True
    for word in ("False", "0", "no"):  # type=bool read all of these as True
        with pytest.raises(InputError, match="unrecognized arguments"):
            parse("--pair-moves", word)
    bools = [f.name for f in FIELDS if isinstance(f.default, bool)]
    assert {"refine_alignment", "pair_moves", "keep_seeds"} <= set(bools)
    for name in bools:  # every boolean parameter comes as a pair of switches
        flag = name.replace("_", "-")
        assert getattr(parse(f"--no-{flag}"), name) is False
        assert getattr(parse(f"--{flag}"), name) is True


@pytest.mark.parametrize(
    "flag,value,needle",
    [
        ("--lam", "0", "--lam must be a positive number"),
        ("--lam", "nan", "--lam"),
        ("--voxel", "-0.1", "--voxel"),
        ("--photo-gamma", "0", "--photo-gamma"),
        ("--c2c-tau", "0", "--c2c-tau"),
        ("--min-seed-share", "0", "--min-seed-share must lie in (0, 1]"),
        ("--seed-view-share", "1.5", "--seed-view-share"),
        ("--unary-seed", "0.5", "--unary-seed"),
        ("--max-views", "0", "--max-views"),
        ("--min-vertices", "0", "--min-vertices"),
        ("--mask-weight", "most", "--mask-weight"),
        ("--split-min-supervoxels", "0", "--split-min-supervoxels must be >= 1"),
        ("--split-min-standing", "-1", "--split-min-standing must be >= 0 (0: off)"),
        ("--enclave-max-supervoxels", "-1", "--enclave-max-supervoxels must be >= 0 (0: off)"),
    ],
)
def test_bad_values_refused_before_any_work(generic_pair, tmp_path, flag, value, needle):  # noqa: F811
    d, _, _ = generic_pair
    with pytest.raises(InputError) as e:  # a choice at parsing, a range by validate()
        args = build_parser().parse_args(
            [
                "detect",
                *pair_flags(d, transform=False),
                "--out",
                str(tmp_path / "o"),
                f"{flag}={value}",
            ]
        )
        params_from_args(args)
    assert needle in str(e.value)
    with pytest.raises(InputError, match="must be float"):
        DetectParams(lam="0.1").validate()


def test_lam_0_refused_by_the_cli_before_loading(generic_pair, tmp_path):  # noqa: F811
    d, _, _ = generic_pair
    t0 = time.perf_counter()
    r = run_cli(
        "detect",
        *pair_flags(d, transform=False),
        "--renderer",
        "embree",
        "--lam",
        "0",
        "--out",
        str(tmp_path / "o"),
    )
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "--lam must be a positive number" in r.stderr
    assert r.stdout == ""  # no stage started (not even the pair's name line)
    assert not (tmp_path / "o").exists() and time.perf_counter() - t0 < 30


def test_users_file_in_out_survives(generic_pair, tmp_path):  # noqa: F811
    d, _, _ = generic_pair
    out = tmp_path / "results"
    out.mkdir()
    (out / "notes.txt").write_text("my notes")
    base = [
        "detect",
        *pair_flags(d),
        "--renderer",
        "embree",
        "--method",
        "seeds",
        "--max-views",
        "4",
        "--width",
        "96",
    ]
    r = run_cli(*base, "--out", str(out))
    assert r.returncode == 2 and "notes.txt" not in r.stderr and "--force" in r.stderr
    assert r.stdout == "" and os.listdir(out) == ["notes.txt"]
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    r = run_cli(*base, "--out", str(a_file), "--force")
    assert r.returncode == 2 and "not a folder" in r.stderr and a_file.read_text() == "x"
    r = run_cli(*base, "--out", str(out), "--force")
    assert r.returncode == 0, r.stderr
    assert (out / "notes.txt").read_text() == "my notes" and (out / "changes.json").is_file()


def test_no_pair_moves_and_max_views_with_auto_viewpoints(generic_pair, tmp_path):  # noqa: F811
    d, _, _ = generic_pair
    pair = [
        "detect",
        *pair_flags(d, frames=True),
        "--renderer",
        "embree",
    ]
    types = {}
    for flag in ("--pair-moves", "--no-pair-moves"):
        out = tmp_path / flag
        r = run_cli(*pair, flag, "--out", str(out))
        assert r.returncode == 0, r.stderr
        changes = json.loads((out / "changes.json").read_text())
        types[flag] = sorted(o["type"] for o in changes["objects"])
        assert changes["params"]["pair_moves"] is (flag == "--pair-moves")
    # The moved cabinet: one pair when pairing, its two places unpaired without.
    assert types["--pair-moves"].count("moved") == 2
    assert "moved" not in types["--no-pair-moves"]
    assert {"added", "removed"} <= set(types["--no-pair-moves"])

    out = tmp_path / "auto"
    r = run_cli(*pair, "--viewpoints", "auto", "--max-views", "5", "--method", "seeds", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "changes.json").read_text())["params"]["views"] == 5


def test_rejected_alignment_is_not_reported_as_refined(monkeypatch):
    from addon.core import align
    from scenes import changing_room

    room = changing_room()
    lines = []
    monkeypatch.setattr(
        align,
        "refine_alignment",
        lambda *a, **k: (
            np.eye(4),
            {"accepted": False, "reason": "too few points", "translation_m": 0.3, "rotation_deg": 4.0},
        ),
    )
    run = Detection(room["reference"], room["rescan"], DetectParams(renderer="embree"), log=lines.append)
    run._refine_alignment()
    assert not any("refined" in line for line in lines)
    assert any("alignment kept as given" in line and "too few points" in line for line in lines)


def test_render_out_follows_the_folder_rules(generic_pair, tmp_path):  # noqa: F811
    d, _, _ = generic_pair
    base = [
        "render",
        *pair_flags(d),
        "--renderer",
        "embree",
        "--max-views",
        "2",
        "--width",
        "64",
    ]
    out = tmp_path / "renders"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    r = run_cli(*base, "--out", str(out))
    assert r.returncode == 2 and "--force" in r.stderr and os.listdir(out) == ["notes.txt"]
    r = run_cli(*base, "--max-views", "0", "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "--max-views" in r.stderr
    fresh = tmp_path / "fresh"
    for _ in range(2):  # the second run replaces the first
        r = run_cli(*base, "--out", str(fresh))
        assert r.returncode == 0, r.stderr
    names = sorted(os.listdir(fresh))
    assert ".scan-changes.json" in names and "reference_000_depth.png" in names
    assert "rescan_001_color.png" in names and "rescan_002_color.png" not in names


def test_blender_command_line_shares_the_flags():
    """``blender -c scan_changes detect`` parses with the same flag builder as headless/run.py."""
    from addon import cli

    argv = [
        "detect",
        "--reference",
        "a.ply",
        "--rescan-mesh",
        "b.ply",
        "--out",
        "o",
        "--no-pair-moves",
        "--lam",
        "0.3",
        "--force",
    ]
    ours = cli.build_parser().parse_args(argv)
    theirs = build_parser().parse_args(argv)
    assert params_from_args(ours) == params_from_args(theirs)
    assert ours.pair_moves is False and ours.force is True and ours.lam == 0.3
