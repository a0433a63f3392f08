"""Write the synthetic benchmark: changing rooms in the 3RScan layout.

    python headless/synth.py --out ROOT [--pairs 12] [--seed 0] [--rescans-per-room 2] [--jobs 1]
                             [--realism exact|sensor]

Writes ``ROOT/3RScan.json``, one folder per scan (mesh, instance labels, semseg, frame
sequence) and ``ROOT/benchmark_truth.json`` (see ``headless/benchmark/rooms.py``).
``--realism exact`` (default) writes the ray-cast surfaces; ``--realism sensor`` the same
rooms and changes, every scan reconstructed from simulated depth frames with a sensor's
structured errors (range, incidence and material bias, flying pixels, multipath,
loop-closure warp, exposure and white balance; TSDF fusion, marching cubes, decimation;
``headless/benchmark/sensor.py``), plus one pair without any change (the last room's
reference state scanned again along another path; ``"no_change": true`` in
``benchmark_truth.json``): ``--pairs 12 --realism sensor`` writes 12 changed pairs and
1 unchanged. The files depend only on
``--pairs``, ``--seed``, ``--rescans-per-room`` and ``--realism``. Exit 0 on
success, 2 on bad arguments, 1 on an internal error.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from addon.core.errors import InputError


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line on stderr, exit 2 (argparse's own usage is noise here)
        print(f"synth.py: {message}", file=sys.stderr)
        sys.exit(2)


def main(argv=None) -> int:
    p = _Parser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="benchmark root folder to write")
    p.add_argument(
        "--pairs",
        type=int,
        default=12,
        help="reference/rescan pairs with changes (default 12; the sensor tier adds 1 unchanged)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rescans-per-room", type=int, default=2)
    p.add_argument("--jobs", type=int, default=1, help="rooms generated in parallel processes")
    p.add_argument(
        "--realism",
        default="exact",
        choices=("exact", "sensor"),
        help="exact ray-cast surfaces, or scans reconstructed from simulated sensor frames",
    )
    a = p.parse_args(argv)
    from headless.benchmark.rooms import generate_benchmark

    t0 = time.perf_counter()

    def progress(done, total):
        print(f"room {done}/{total} written ({time.perf_counter() - t0:.1f} s)", file=sys.stderr, flush=True)

    try:
        truth = generate_benchmark(
            a.out,
            pairs=a.pairs,
            seed=a.seed,
            rescans_per_room=a.rescans_per_room,
            jobs=max(1, a.jobs),
            progress=progress,
            realism=a.realism,
        )
    except InputError as e:
        print(f"synth.py: {e}", file=sys.stderr)
        return 2
    rescans = [s for s in truth["scans"].values() if s["role"] == "rescan"]
    n_changes = sum(len(s["changes"]) for s in rescans)
    n_same = sum(bool(s.get("no_change")) for s in rescans)
    same = f", {n_same} without change" if n_same else ""
    print(
        f"wrote {len(rescans)} pairs ({n_changes} object changes{same}) to {a.out} in {time.perf_counter() - t0:.1f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
