"""The design the code cites lives in the repo: every ``DESIGN.md §N`` points at a section."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DESIGN = ROOT / "addon" / "DESIGN.md"


def _sections():
    return {int(m) for m in re.findall(r"^## (\d+)\. ", DESIGN.read_text(), flags=re.M)}


def _citations():
    for path in [
        *ROOT.glob("addon/**/*.py"),
        *ROOT.glob("headless/**/*.py"),
        ROOT / "README.md",
        *ROOT.glob("docs/*.md"),
        ROOT / "requirements.txt",
    ]:
        for m in re.finditer(r"(ARCHITECTURE|DESIGN)(\.md)? (§|section )(\d+)", path.read_text()):
            yield path.relative_to(ROOT).as_posix(), m.group(1), int(m.group(4))


def test_every_citation_points_into_the_design_in_the_repo():
    sections = _sections()
    assert sections >= set(range(1, 9))
    cites = list(_citations())
    assert len(cites) >= 20  # the code does cite it
    wrong = [c for c in cites if c[1] != "DESIGN" or c[2] not in sections]
    assert wrong == []


def test_every_run_parameter_is_in_the_design_table():
    import dataclasses

    from addon.core.pipeline import DetectParams

    text = DESIGN.read_text()
    table = text[text.index("<!-- params:start -->") : text.index("<!-- params:end -->")]
    missing = [f.name for f in dataclasses.fields(DetectParams) if f"`{f.name}`" not in table]
    assert missing == []
