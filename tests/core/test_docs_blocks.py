"""README.md and docs/*.md: every figure sits in a block a named command writes, every
writer points at the file that holds its block, and the README stays short (issue 27)."""

import re
from pathlib import Path

import pytest

from addon.core.errors import InputError
from headless.readme_blocks import markers, write_between_markers

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
START = re.compile(r"^<!-- ([a-z0-9-]+):start -->$", re.M)


def _blocks(path):
    return START.findall(path.read_text(encoding="utf-8"))


def _marker_of(command: str) -> "str | None":
    """The block a writer's command line writes: ``--marker NAME``, or the fixed block of
    ``bench.py SUB``, ``bench_ui.py`` and ``extension_matrix.py``; None when it names none."""
    m = re.search(r"--marker (\S+?)`?(\s|$|\))", command)
    if m:
        return m.group(1)
    m = re.search(r"headless/bench\.py (\w+)", command)
    if m:
        return f"bench-{m.group(1)}"
    if "headless/extension_matrix.py" in command:
        return "extension-matrix"
    if "headless/bench_ui.py" in command:
        return "bench-ui"
    return None


# -- write_between_markers ----------------------------------------------------------------


def test_write_between_markers_replaces_only_its_block(tmp_path):
    f = tmp_path / "page.md"
    f.write_text(
        "head\n<!-- a:start -->\nold\n<!-- a:end -->\nmiddle\n<!-- b:start -->\nb\n<!-- b:end -->\ntail\n",
        encoding="utf-8",
    )
    write_between_markers(f, "a", "\nnew 1\nnew 2\n")
    assert f.read_text(encoding="utf-8") == (
        "head\n<!-- a:start -->\nnew 1\nnew 2\n<!-- a:end -->\nmiddle\n<!-- b:start -->\nb\n<!-- b:end -->\ntail\n"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["page.md"]  # no temporary left


@pytest.mark.parametrize(
    "text, says",
    [
        ("no block here\n", "has no <!-- a:start --> ... <!-- a:end --> markers"),
        ("<!-- a:start -->\nx\n", "has no <!-- a:start --> ... <!-- a:end --> markers"),
        ("<!-- a:end -->\nx\n<!-- a:start -->\n", "has <!-- a:end --> before <!-- a:start -->"),
        ("<!-- a:start -->\n<!-- a:end -->\n<!-- a:start -->\n<!-- a:end -->\n", "one each"),
        ("<!-- ab:start -->\n<!-- ab:end -->\n", "has no <!-- a:start -->"),
    ],
)
def test_write_between_markers_refuses_a_file_without_exactly_one_block(tmp_path, text, says):
    f = tmp_path / "page.md"
    f.write_text(text, encoding="utf-8")
    with pytest.raises(InputError) as err:
        write_between_markers(f, "a", "figures")
    assert str(f) in str(err.value) and says in str(err.value)
    assert f.read_text(encoding="utf-8") == text  # nothing written
    assert sorted(p.name for p in tmp_path.iterdir()) == ["page.md"]


def test_write_between_markers_refuses_a_missing_file(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        write_between_markers(tmp_path / "README.md", "a", "figures")
    assert list(tmp_path.iterdir()) == []


# -- the pages ----------------------------------------------------------------------------


def test_readme_is_short_and_the_pages_exist():
    assert len(README.read_text(encoding="utf-8").splitlines()) <= 250
    names = {p.name for p in PAGES}
    assert {"benchmark.md", "ablations.md", "sam.md", "speed.md", "extension.md"} <= names


def test_every_block_is_in_one_page_once():
    seen = {}
    for page in PAGES:
        text = page.read_text(encoding="utf-8")
        for name in _blocks(page):
            start, end = markers(name)
            assert text.count(start) == 1 and text.count(end) == 1, (page.name, name)
            assert text.index(start) < text.index(end), (page.name, name)
            assert name not in seen, (name, seen.get(name), page.name)
            seen[name] = page
    # where the generated figures live
    where = {n: p.relative_to(ROOT).as_posix() for n, p in seen.items()}
    assert {n for n in where if n.startswith("benchmark") and "headline" not in n} == {
        "benchmark",
        "benchmark-tuning",
        "benchmark-tuning2",
        "benchmark-tuning3",
        "benchmark-exact",
        "benchmark-report4",
        "benchmark-report5",
        "benchmark-hololens23",
        "benchmark-hololens25",
        "benchmark-hololens38",
    }
    for name, page in where.items():
        if name.startswith("benchmark-headline"):
            assert page == "README.md"
        elif name.startswith("benchmark"):
            assert page == "docs/benchmark.md", name
        elif name.startswith(("ablation-", "oracle-masks")):
            assert page == "docs/ablations.md", name
        elif name == "bench-sam":
            assert page == "docs/sam.md"
        elif name in ("bench-render", "bench-detect", "bench-large", "bench-pairing"):
            assert page == "docs/speed.md", name
        elif name in ("extension-matrix", "bench-ui"):
            assert page == "docs/extension.md", name
    assert {"benchmark-headline", "benchmark-headline-hololens"} <= set(where)
    assert len(where) >= 30


def test_every_block_has_the_command_that_makes_it_beside_it():
    for page in PAGES:
        rel = page.relative_to(ROOT).as_posix()
        lines = page.read_text(encoding="utf-8").splitlines()
        for i, line in enumerate(lines):
            m = START.match(line)
            if not m:
                continue
            before = [ln for ln in lines[:i] if ln.strip()][-1]
            assert "made by" in before, (rel, m.group(1), before)
            commands = re.findall(r"`([^`]*headless/[^`]*)`", before)
            assert commands, (rel, m.group(1), before)
            for command in commands:
                if "--readme" in command:
                    assert re.search(rf"--readme {re.escape(rel)}(\s|$)", command), (rel, command)
                    assert _marker_of(command) == m.group(1), (rel, command)


def test_each_tune_block_says_the_command_named_beside_it():
    """The ``made by`` line of an ablation is the command its block's first line records."""
    text = (ROOT / "docs" / "ablations.md").read_text(encoding="utf-8")
    pairs = re.findall(
        r"made by: `\.venv/bin/python (headless/tune\.py [^`]*?) --readme "
        r"docs/ablations\.md --marker ([a-z0-9-]+)`\n\n<!-- \2:start -->\n(.*)\n",
        text,
    )
    assert len(pairs) == len(_blocks(ROOT / "docs" / "ablations.md")) >= 18  # one per block
    for command, name, first in pairs:
        if name == "oracle-masks-creases":  # not yet run: an empty block
            assert first == f"<!-- {name}:end -->"
            continue
        assert first.startswith(f"`{command}`: "), (name, command, first)


def test_every_writer_in_the_makefile_writes_a_block_its_file_holds():
    make = (ROOT / "Makefile").read_text(encoding="utf-8")
    writers = [ln.strip() for ln in make.splitlines() if "--readme" in ln]
    assert len(writers) >= 8
    for line in writers:
        path = re.search(r"--readme (\S+)", line).group(1)
        assert path != "README.md" or "pool_seeds" in line, line
        name = _marker_of(line)
        assert name and name in _blocks(ROOT / path), (line, path, name)


def test_links_between_the_pages_resolve():
    def slug(heading):
        return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")

    for page in PAGES:
        text = page.read_text(encoding="utf-8")
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+://", target):
                continue
            file, _, anchor = target.partition("#")
            dest = (page.parent / file).resolve() if file else page
            assert dest.exists(), (page.name, target)
            if anchor and dest.suffix == ".md":
                heads = re.findall(r"^#+ (.+)$", dest.read_text(encoding="utf-8"), flags=re.M)
                assert anchor in {slug(h) for h in heads}, (page.name, target)
