"""The panel accepts exactly what the validation does (issue 27): every parameter the panel
sets has the limits and choices of its DetectParams metadata, the slider's ends validate
and a step beyond them is refused; the progress bar counts the pipeline's own stages."""

import dataclasses

import pytest

from tests.blender.test_addon import PKG  # noqa: F401  (loads the package as scan_changes)

# isort: split
from scan_changes.addon.core import params as P, pipeline
from scan_changes.addon.core.errors import InputError
from scan_changes.addon.ui import detection_run, properties


def _prop(name):
    return properties.ScanChangesSettings.__annotations__[name]


def _validate(name, value):
    # The largest render would not fit in this machine's memory: the limit is the size.
    P.DetectParams(**{name: value}, **({"max_views": 1} if name == "width" else {})).validate()


@pytest.fixture(autouse=True)
def plenty_of_memory(monkeypatch):
    monkeypatch.setattr(P, "available_memory", lambda: 1 << 62)


@pytest.mark.parametrize("name", properties.PARAM_FIELDS)
def test_panel_limits_and_choices_equal_validations(name):
    prop, s = _prop(name), P.spec(name)
    kw = prop.keywords
    assert kw["name"] == s.label and kw["default"] == P.default(name)
    if s.choices:
        assert [item[0] for item in kw["items"]] == list(s.choices)
        for choice in s.choices:
            if name == "segmenter" and choice == "sam":
                continue  # needs its files: params_from_settings asks for them
            _validate(name, choice)
        return
    if isinstance(P.default(name), bool):
        return
    integer = isinstance(P.default(name), int)
    step = 1 if integer else s.step
    assert ("min" in kw) == (s.low is not None) and ("max" in kw) == (s.high is not None)
    if "min" in kw:
        _validate(name, kw["min"])  # the slider's end is valid
        with pytest.raises(InputError):
            _validate(name, kw["min"] - step)  # a step beyond it is not
        if not s.low_open:
            assert kw["min"] == s.low
    if "max" in kw:
        _validate(name, kw["max"])
        with pytest.raises(InputError):
            _validate(name, kw["max"] + step)
        if not s.high_open:
            assert kw["max"] == s.high
    if "soft_max" in kw:
        assert kw.get("max", float("inf")) >= kw["soft_max"] >= kw.get("min", -float("inf"))


def test_confidence_slider_limits_are_the_metadatas():
    s = P.spec("min_confidence")
    for name in ("min_confidence", "min_confidence_value"):
        kw = _prop(name).keywords
        assert (kw["min"], kw["max"]) == (s.low, s.high)


def test_pose_sources_are_the_viewpoints():
    assert set(detection_run._VIEWPOINTS.values()) == set(P.spec("viewpoints").choices)
    assert {k for k, *_ in properties.POSE_SOURCES} == set(detection_run._VIEWPOINTS)


def test_panel_fields_are_detect_params_fields():
    fields = {f.name for f in dataclasses.fields(P.DetectParams)}
    assert set(properties.PARAM_FIELDS) <= fields


def test_progress_counts_the_pipelines_stages_check_included():
    assert detection_run.STAGES is pipeline.STAGES and detection_run.STAGES[0] == "check"

    class _Run:
        done, stage, fraction = False, "check", 0.5

    progress = detection_run.DetectionRun.progress.fget
    at_check = progress(_Run())
    _Run.stage, _Run.fraction = "poses", 0.0
    assert 0 < at_check < progress(_Run())  # "check" moves the bar
