"""The run's parameters have one source (issue 27): every DetectParams field's metadata, the
validation made from it, DESIGN.md §4's table, the stage functions' defaults, the stage
list, and the files a run opens checked before its first stage."""

import dataclasses
import inspect
from pathlib import Path

import numpy as np
import pytest

from addon.core import c2c, objects, optimise, params as P, pipeline, sanity, seeds, supervoxels, visibility
from addon.core.errors import InputError
from addon.core.params import DetectParams, Spec, flag, specs

ROOT = Path(__file__).resolve().parents[2]


def test_every_field_has_metadata():
    fields = dataclasses.fields(DetectParams)
    assert len(fields) >= 30
    for f in fields:
        s = f.metadata.get("spec")
        assert isinstance(s, Spec), f.name
        assert s.label and s.help and s.source, f.name
        d = f.default
        if s.choices:
            assert isinstance(d, str) and d in s.choices, f.name
        if s.low is not None or s.high is not None:
            assert isinstance(d, (int, float)) and not isinstance(d, bool), f.name
            assert s.accepts(d), f.name  # the default lies in its own range
        if isinstance(d, (int, float)) and not isinstance(d, bool):
            assert s.low is not None, f"{f.name}: a number needs a range"
        assert s.file in ("", "onnx", "folder"), f.name
        if s.file:
            assert isinstance(d, str) and d == "", f.name
    # Labels tell the fields apart in the panel and in its messages.
    assert len({s.label for s in specs().values()}) == len(fields)
    assert pipeline.DetectParams is DetectParams  # the old import keeps working


def test_validation_is_made_of_the_metadata():
    DetectParams().validate()
    for name, s in specs().items():
        if s.choices:
            for c in s.choices:
                if name == "segmenter" and c == "sam":
                    continue  # needs its files (below)
                DetectParams(**{name: c}).validate()
            with pytest.raises(InputError, match=flag(name)):
                DetectParams(**{name: "no-such-choice"}).validate()
        if s.low is None:
            continue
        integer = isinstance(P.default(name), int)
        step = 1 if integer else 1e-9
        cast = int if integer else float
        below = cast(s.low) if s.low_open else cast(s.low - step)
        with pytest.raises(InputError, match=flag(name)) as e:
            DetectParams(**{name: below}).validate()
        assert s.range_text() in str(e.value)
        if s.high is not None:
            above = cast(s.high) if s.high_open else cast(s.high + step)
            with pytest.raises(InputError, match=flag(name)):
                DetectParams(**{name: above}).validate()
        if not integer:
            with pytest.raises(InputError, match=flag(name)):
                DetectParams(**{name: float("nan")}).validate()
    # For the panel the message names the label a Blender user sees, not the flag.
    with pytest.raises(InputError) as e:
        DetectParams(lam=0.0).validate(ui=True)
    assert "Potts weight" in str(e.value) and "--lam" not in str(e.value)


def test_design_table_is_made_from_the_metadata():
    from headless.design_table import DESIGN, design_table

    text = DESIGN.read_text()
    start, end = "<!-- params:start -->\n", "<!-- params:end -->"
    held = text[text.index(start) + len(start) : text.index(end)]
    assert held == design_table(), "run .venv/bin/python headless/design_table.py"
    for name, s in specs().items():
        assert f"| `{name}` |" in held and s.source in held


def test_stage_functions_take_the_runs_defaults():
    d = DetectParams()

    def defaults(fn):
        return {
            k: v.default
            for k, v in inspect.signature(fn).parameters.items()
            if v.default is not inspect.Parameter.empty
        }

    opt = defaults(optimise.optimise_changes)
    assert opt["lam"] == d.lam and opt["min_seed_share"] == d.min_seed_share
    assert opt["unary"][0] == d.unary_seed
    assert defaults(optimise.fill_enclaves)["max_supervoxels"] == d.enclave_max_supervoxels
    assert defaults(objects.connected_objects)["voxel"] == d.voxel
    assert defaults(objects.connected_objects)["min_points"] == d.min_vertices
    split = defaults(objects.split_by_masks)
    assert split["min_supervoxels"] == d.split_min_supervoxels
    assert defaults(objects.object_score)["voxel"] == d.voxel
    seed = defaults(seeds.compute_seeds)
    assert (seed["min_diff"], seed["min_view_share"]) == (d.seed_threshold, d.seed_view_share)
    assert defaults(visibility.seen_free)["margin"] == d.seen_margin
    sv = defaults(supervoxels.vccs)
    assert (sv["voxel"], sv["seed"]) == (d.sv_voxel, d.sv_seed)
    assert defaults(sanity.check_pair)["max_vertices"] == d.max_vertices
    cc = defaults(c2c.detect_c2c)
    assert (cc["tau"], cc["voxel"], cc["min_vertices"]) == (d.c2c_tau, d.voxel, d.min_vertices)


def test_stage_modules_take_their_defaults_from_detect_params():
    """No stage module retypes a run default: params.py imports none of them (only the
    fitted confidence), so each constant can only be DetectParams' own."""
    import ast

    text = (ROOT / "addon" / "core" / "params.py").read_text()
    imported = {
        node.module for node in ast.walk(ast.parse(text)) if isinstance(node, ast.ImportFrom) and node.level == 1
    }
    assert imported == {"confidence", "errors"}
    for module, name, field in [
        (seeds, "SEED_MIN_DIFF", "seed_threshold"),
        (seeds, "SEED_VIEW_SHARE", "seed_view_share"),
        (visibility, "SEEN_MARGIN", "seen_margin"),
        (supervoxels, "SV_VOXEL", "sv_voxel"),
        (supervoxels, "SV_SEED", "sv_seed"),
        (sanity, "MAX_VERTICES", "max_vertices"),
        (optimise, "DEFAULT_LAM", "lam"),
        (optimise, "DEFAULT_MIN_SEED_SHARE", "min_seed_share"),
        (optimise, "DEFAULT_UNARY_SEED", "unary_seed"),
        (optimise, "ENCLAVE_MAX_SUPERVOXELS", "enclave_max_supervoxels"),
        (objects, "DEFAULT_VOXEL", "voxel"),
        (objects, "MIN_OBJECT_VERTICES", "min_vertices"),
        (objects, "SPLIT_MIN_SUPERVOXELS", "split_min_supervoxels"),
        (objects, "SPLIT_CONCAVE_DEG", "split_concave_deg"),
        (objects, "SPLIT_MIN_STANDING", "split_min_standing"),
        (objects, "SPLIT_SCORE_FACTOR", "split_score"),
        (c2c, "TAU", "c2c_tau"),
    ]:
        source = (ROOT / "addon" / "core" / f"{module.__name__.rsplit('.', 1)[1]}.py").read_text()
        assert f'{name} = default("{field}")' in source, (module.__name__, name)


def test_the_stage_list_is_the_pipelines(tmp_path):
    from scenes import changing_room

    assert pipeline.STAGES[0] == "check" and pipeline.STAGES[-1] == "done"
    room = changing_room()
    run = pipeline.Detection(
        room["reference"],
        room["rescan"],
        DetectParams(renderer="embree", method="seeds", width=64, max_views=4, refine_alignment=True),
    )
    seen = []
    for stage, fraction in run.steps():
        assert stage in pipeline.STAGES and 0 <= fraction <= 1
        if not seen or seen[-1] != stage:
            seen.append(stage)
    assert seen == [s for s in pipeline.STAGES if s in seen]  # in the list's order
    assert seen[:2] == ["check", "poses"] and seen[-1] == "done"
    assert list(run.result.timings) == [k for k in pipeline.timing_keys() if k in run.result.timings]


# ------------------------------------------------------------ files checked before any work


def _onnx_pair(tmp_path):
    from tiny_sam_models import build_sam_decoder, build_sam_encoder

    return (str(build_sam_encoder(tmp_path / "enc.onnx")), str(build_sam_decoder(tmp_path / "dec.onnx")))


def test_sam_files_are_checked_before_the_first_stage(tmp_path):
    enc, dec = _onnx_pair(tmp_path)
    DetectParams(segmenter="sam", sam_encoder=enc, sam_decoder=dec).validate()
    text = tmp_path / "notes.onnx"
    text.write_text("not a model")
    empty = tmp_path / "empty.onnx"
    empty.write_bytes(b"")
    for bad, needle in (
        (str(tmp_path / "missing.onnx"), "no such file"),
        (str(tmp_path), "not a file"),
        (str(text), "not an ONNX model"),
        (str(empty), "not an ONNX model"),
    ):
        with pytest.raises(InputError, match=needle) as e:
            DetectParams(segmenter="sam", sam_encoder=enc, sam_decoder=bad).validate()
        assert "--sam-decoder" in str(e.value) and bad in str(e.value)
    # A Detection is refused when it is made: no stage runs.
    from scenes import changing_room

    room = changing_room()
    with pytest.raises(InputError, match="--sam-decoder"):
        pipeline.Detection(
            room["reference"],
            room["rescan"],
            DetectParams(renderer="embree", segmenter="sam", sam_encoder=enc, sam_decoder=str(text)),
        )


def test_cache_folder_is_checked_before_the_first_stage(tmp_path):
    DetectParams(cache_dir=str(tmp_path / "new" / "cache")).validate()  # can be made
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    with pytest.raises(InputError, match="not a folder.*--cache-dir"):
        DetectParams(cache_dir=str(a_file)).validate()
    with pytest.raises(InputError, match="--cache-dir"):
        DetectParams(cache_dir=str(a_file / "below")).validate()
    assert not (tmp_path / "new").exists()  # validation makes nothing


def test_a_missing_frame_image_is_refused_in_the_check_stage(tmp_path):
    from scenes import changing_room

    room = changing_room()
    frames = room["rescan"].frames
    paths = []
    for i in range(len(frames)):
        path = tmp_path / f"frame_{i:03d}.jpg"
        path.write_bytes(b"\xff\xd8")
        paths.append(str(path))
    Path(paths[len(paths) // 2]).unlink()
    rescan = dataclasses.replace(room["rescan"], frames=dataclasses.replace(frames, color_paths=paths))
    run = pipeline.Detection(room["reference"], rescan, DetectParams(renderer="embree"))
    steps = run.steps()
    assert next(steps) == ("check", 0.0)
    with pytest.raises(InputError, match="rescan's colour frame is missing") as e:
        next(steps)
    assert paths[len(paths) // 2] in str(e.value)
    assert "poses" not in run.timings and not run.sides


def test_numbers_in_messages_keep_the_cli_wording():
    with pytest.raises(InputError, match=r"--lam must be a positive number, not 0.0"):
        DetectParams(lam=0.0).validate()
    with pytest.raises(InputError, match=r"--min-seed-share must lie in \(0, 1\]"):
        DetectParams(min_seed_share=0.0).validate()
    with pytest.raises(InputError, match=r"--split-min-standing must be >= 0 \(0: off\)"):
        DetectParams(split_min_standing=-1).validate()
    assert np.isfinite(P.available_memory())
