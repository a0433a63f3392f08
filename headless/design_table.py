"""DESIGN.md §4's parameter table, made from the run parameters' metadata.

Usage::

    .venv/bin/python headless/design_table.py        # rewrites the params block of addon/DESIGN.md

Every :class:`~addon.core.params.DetectParams` field is one row: its default and, from its
:class:`~addon.core.params.Spec`, where that default came from. ``tests/core/test_params.py``
checks that the file holds exactly this table.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from addon.core.params import default, spec, specs  # noqa: E402

DESIGN = ROOT / "addon" / "DESIGN.md"
BLOCK = "params"


def shown_default(name: str) -> str:
    """The default of field ``name`` as the table shows it."""
    s, v = spec(name), default(name)
    if s.shown:
        return s.shown
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, str):
        return f"`{v}`" if v else "—"
    if isinstance(v, int):
        text = f"{v:,}"
    elif s.unit == "m" and round(v, 2) == v:
        text = f"{v:.2f}"
    else:
        text = f"{v:g}"
    return text + {"degrees": "°"}.get(s.unit, f" {s.unit}" if s.unit else "")


def design_table() -> str:
    """The table (Markdown, without the markers)."""
    lines = ["| parameter | default | source and why |", "|---|---|---|"]
    for name, s in specs().items():
        lines.append(f"| `{name}` | {shown_default(name)} | {s.source} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from headless.readme_blocks import write_between_markers

    write_between_markers(DESIGN, BLOCK, design_table())
    print(f"{DESIGN.relative_to(ROOT)}: parameter table written ({len(specs())} rows)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
