"""Score change detections against a 3RScan-layout benchmark (real or synthetic).

    python headless/score.py --root ROOT --pred OUT [--json] [--split validation]
                             [--rescan ID ...] [--objects]

Reads ``OUT/<rescan_id>/changes.json`` for every rescan in ``ROOT/3RScan.json`` and prints
Recall@0.20/0.25/0.50 and AP@0.25 with IoU on vertex sets and on a 10 cm voxel grid,
per change type, and the predecessor's per-scan mean (see ``headless/benchmark/evaluate.py``).
``--json`` prints every number as one JSON object instead. Exit 0 on success, 2 on bad
input, 1 on an internal error.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from addon.core.errors import InputError


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        print(f"score.py: {message}", file=sys.stderr)
        sys.exit(2)


def main(argv=None) -> int:
    p = _Parser(description=__doc__.split("\n")[0])
    p.add_argument("--root", required=True, help="3RScan root (3RScan.json + scan folders)")
    p.add_argument("--pred", required=True, help="folder with <rescan_id>/changes.json")
    p.add_argument("--json", action="store_true", help="print all numbers as JSON")
    p.add_argument("--split", default=None, help="only reference entries of this type (default: all but test)")
    p.add_argument("--rescan", action="append", default=None, help="only this rescan (repeatable)")
    p.add_argument("--objects", action="store_true", help="also list every ground-truth object")
    a = p.parse_args(argv)
    from headless.benchmark.evaluate import evaluate_root, format_report

    try:
        m = evaluate_root(a.root, a.pred, split=a.split, rescans=a.rescan)
    except InputError as e:
        print(f"score.py: {e}", file=sys.stderr)
        return 2
    print(json.dumps(m) if a.json else format_report(m, per_object=a.objects))
    return 0


if __name__ == "__main__":
    sys.exit(main())
