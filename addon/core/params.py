"""Every parameter of a run, once: :class:`DetectParams` and, per field, its metadata.

Each field carries a :class:`Spec` (``dataclasses.fields(DetectParams)[i].metadata["spec"]``):
the panel's label, one line of help, the choices or the range it must lie in, and where
its default came from. Everything else is made from it:

* :meth:`DetectParams.validate` (choices, types, ranges, the files a run will open);
* the command line's flags (``addon/cli.py``: help, choices, ranges in ``--help``);
* the Blender panel's properties (``addon/ui/properties.py``: name, tooltip, limits
  from :func:`panel_limits`);
* DESIGN.md §4's parameter table (``headless/design_table.py`` writes it,
  ``tests/core/test_params.py`` checks the file holds it).

A default that a stage function also takes (the solver's ``lam``, the object grid's
``voxel``, the supervoxels' ``sv_voxel`` ...) is defined here only: the stage module
derives its constant from this class (``optimise.DEFAULT_LAM = default("lam")``) and its
function takes that, so the function and the run cannot differ. ``min_confidence``'s
default is the fitted one, read from ``data/confidence.json`` (:mod:`.confidence`).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# The fitted default of min_confidence (confidence.py imports nothing of the add-on; the
# stage modules import this module for their defaults, so it imports none of them).
from .confidence import MIN_CONFIDENCE
from .errors import InputError

METHODS = ("sam-color", "sam-depth", "sam-both", "seeds", "photo", "c2c")
RENDERERS = ("cycles", "embree")
SEGMENTERS = ("default", "sam")
VIEWPOINTS = ("frames", "auto", "both")
SAM_MODES = ("amg", "seeds")
MASK_WEIGHTS = ("any", "fraction", "majority")

#: Upper bounds of the render size: beyond them no laptop holds the renders.
MAX_WIDTH = 8192
MAX_VIEWS = 2000
#: Bytes a run holds per rendered pixel and view, both scans together (depth, colour,
#: normals, triangle ids and the seed maps; a 4:3 image assumed before the frames are read).
RENDER_BYTES_PER_PIXEL = 64


@dataclass(frozen=True)
class Spec:
    """What one :class:`DetectParams` field is.

    ``low``/``high`` bound a number (``None``: unbounded on that side), ``low_open`` /
    ``high_open`` exclude the bound itself. ``note`` says what a special value means
    ("0: off"). ``step`` is the panel's smallest step inside an open bound (its slider
    cannot take the bound itself). ``file`` names what a path field must be: "onnx" (an
    ONNX model file) or "folder" (a folder that exists or can be made). ``shown`` is the
    default as DESIGN's table shows it, when the value alone would not say it.
    """

    label: str
    help: str
    source: str
    choices: tuple = ()
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    unit: str = ""
    note: str = ""
    soft_max: float | None = None
    step: float = 0.001
    file: str = ""
    shown: str = ""

    def range_text(self) -> str:
        """The range in words, as the messages and ``--help`` say it ("" when unbounded)."""
        unit = f" {self.unit}" if self.unit else ""
        if self.low is None and self.high is None:
            text = ""
        elif self.high is None:
            if self.low == 0 and self.low_open:
                text = "be a positive number"
            else:
                text = f"be {'>' if self.low_open else '>='} {_num(self.low)}{unit}"
        else:
            lo = "(" if self.low_open else "["
            hi = ")" if self.high_open else "]"
            text = f"lie in {lo}{_num(self.low)}, {_num(self.high)}{hi}{unit}"
        if text and self.note:
            text += f" ({self.note})"
        return text

    def accepts(self, v) -> bool:
        """``v`` (a number) lies in the range."""
        if not np.isfinite(v):
            return False
        if self.low is not None and (v <= self.low if self.low_open else v < self.low):
            return False
        if self.high is not None and (v >= self.high if self.high_open else v > self.high):
            return False
        return True


def _num(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _p(default, label: str, help: str, source: str, **kw):
    """A DetectParams field with its :class:`Spec`."""
    return dataclasses.field(default=default, metadata={"spec": Spec(label=label, help=help, source=source, **kw)})


_POSITIVE = dict(low=0.0, low_open=True)
_SHARE = dict(low=0.0, high=1.0, low_open=True)  # (0, 1]


@dataclass
class DetectParams:
    """Every parameter of a run, with its default (JSON-ready via ``asdict``).

    The method's parameters follow the paper and its predecessor's public code; the ones
    the paper leaves open were chosen on the benchmark's tuning seeds. Each field's
    :class:`Spec` says which, and DESIGN.md §4's table (made from them) lists them all.
    """

    method: str = _p(
        "sam-depth",
        "Method",
        "change detection method",
        "paper (its methods and baselines); `sam-depth` is the cheapest mask method (one mask "
        "kind) and led at R@0.50 on the sensor tier's tuning seed when it was chosen; `sam-both` "
        "led at AP@0.25 there at the cost of both mask kinds (the figures: docs/benchmark.md, "
        '"Sensor tier, tuning seed (0)")',
        choices=METHODS,
    )
    segmenter: str = _p(
        "default",
        "Segmenter",
        "2D mask generator of the mask methods",
        "design: the weights-free default (colour regions, depth jumps, creases) so the "
        "pipeline runs without SAM weights; `sam` takes the user's ONNX files",
        choices=SEGMENTERS,
    )
    sam_encoder: str = _p(
        "",
        "SAM encoder",
        "SAM/SAM2 encoder ONNX file (segmenter sam)",
        "the user's ONNX export (its interface: below)",
        file="onnx",
    )
    sam_decoder: str = _p(
        "",
        "SAM decoder",
        "SAM/SAM2 decoder ONNX file (segmenter sam)",
        "the user's ONNX export (its interface: below)",
        file="onnx",
    )
    renderer: str = _p(
        "cycles",
        "Renderer",
        "depth and colour renderer",
        "design: Blender's own renderer; `embree` is the fast cross-check",
        choices=RENDERERS,
    )
    viewpoints: str = _p(
        "frames",
        "Poses",
        "render poses: the rescan's frames, coverage viewpoints, or both",
        "paper (the rescan's poses); `auto`/`both` add coverage viewpoints",
        choices=VIEWPOINTS,
    )
    width: int = _p(
        320,
        "Render width",
        "render width (the height keeps the frames' aspect)",
        "design: the predecessor's 400 px order of size; height keeps the frames' aspect",
        low=16,
        high=MAX_WIDTH,
        unit="px",
        soft_max=1280,
    )
    max_views: int = _p(
        40,
        "Views",
        "poses used, evenly spaced along the sequence",
        "design: evenly spaced along the sequence",
        low=1,
        high=MAX_VIEWS,
        soft_max=200,
    )
    refine_alignment: bool = _p(
        True, "Refine alignment", "refine the rescan-to-reference alignment (trimmed ICP)", "design (§7)"
    )
    seed_threshold: float = _p(
        0.10,
        "Seed depth difference",
        "depth difference that makes a pixel a seed (floor under the GHT threshold)",
        "pred. (floor under the GHT threshold, ν = 1000, τ = 300, κ = 0, ω = 0 in mm)",
        unit="m",
        soft_max=0.5,
        **_POSITIVE,
    )
    seed_view_share: float = _p(
        0.3,
        "Seed view share",
        "share of its views that must seed a vertex",
        "design (§7): a vertex is a seed when seeded in this share of its views",
        **_SHARE,
    )
    seen_margin: float = _p(
        0.05,
        "Seen margin",
        "a seed needs the other scan's own cameras to have seen free space this far in front of their surface",
        "design (§8): a seed stands only where the other scan's own cameras saw free space "
        "this far in front of their surface",
        low=0.0,
        unit="m",
    )
    sv_voxel: float = _p(
        0.008,
        "Supervoxel voxel",
        "VCCS voxel (raised to the scan's resolution)",
        "PCL (raised to the scan's own resolution)",
        unit="m",
        **_POSITIVE,
    )
    sv_seed: float = _p(
        0.10,
        "Supervoxel seed",
        "VCCS seed resolution",
        "PCL / paper (colour 0.2, spatial 0.4, normal 1.0 weights fixed)",
        unit="m",
        **_POSITIVE,
    )
    unary_seed: float = _p(
        0.8,
        "Seed unary",
        "changed-probability given to seed supervoxels",
        "paper (others 0.5)",
        low=0.5,
        high=1.0,
        low_open=True,
        high_open=True,
    )
    lam: float = _p(
        0.3,
        "Potts weight",
        "weight of same-mask edges, per mean supervoxel (how far a seed spreads)",
        "tuned (per mean supervoxel) with `min_seed_share` on the sensor tier's tuning seed, "
        "after the split and the wider crease test: (0.1, 0.3), (0.1, 0.6) and (0.15, 0.6) "
        "gave the same, best, recall, above (0.2, 0.15); re-checked with `refine_cut` on: "
        "lam 0.15, lam 0.6 and share 0.15 each did no better than (0.1, 0.3) in recall and "
        "worse in AP@0.25 (no block holds this sweep: `headless/tune.py --root "
        "out/bench_sensor_seed0 --grid lam=0.15,0.3,0.6 min_seed_share=0.1,0.15` re-makes it); "
        "the solver's own default (`core/optimise.py`) is the same constant",
        soft_max=1.0,
        step=0.0001,
        **_POSITIVE,
    )
    mask_weight: str = _p(
        "majority",
        "Mask edge weight",
        "same-mask edge: any (shared in >= 1 image) | fraction of the views | majority "
        "(shared in >= half the views seeing both)",
        "tuned: an edge is same-mask when at least half the views that see both supervoxels "
        "agree; `any` is the paper's rule (a shared mask in ≥ 1 image), `fraction` weighs by "
        "the share of views",
        choices=MASK_WEIGHTS,
    )
    min_seed_share: float = _p(
        0.1,
        "Seed share",
        "a component is changed when this share of it is seeded",
        "tuned with `lam` (above); 0.35 was worse with the first masks; the solver's own default is the same constant",
        **_SHARE,
    )
    keep_seeds: bool = _p(
        True,
        "Keep seeds",
        "seeded supervoxels stay changed (masks only add to them)",
        "tuned (§8): seeded supervoxels stay changed, so masks only add to the seeds",
    )
    refine_cut: bool = _p(
        True,
        "Refine cut",
        "a component cut pursuit left unchanged though seeded gets one exact two-label min-cut",
        "design (§8), measured on the tuning seed: a component cut pursuit left unchanged "
        "though it holds seeds gets one exact two-label min-cut of the same energy (objects "
        "the greedy split misses)",
    )
    trim_share: float = _p(
        0.2,
        "Flood trim share",
        "a changed component seeded below this share loses, by one min-cut at this share, what bleeding masks flooded",
        "design (§8), tuned on tuning seeds 0 and 2: a changed component seeded below this "
        "share gets one exact two-label min-cut at this share and loses the side it labels "
        "unchanged (a flood); it raised `sam-depth`'s recall and AP@0.25 on seed 2 and left "
        "seed 0 unchanged; 0.15 did the same, 0.3 cut a bed on seed 0 (docs/ablations.md, "
        '"Flood trim and split rank")',
        low=0.0,
        high=1.0,
        high_open=True,
        note="0: off",
    )
    enclave_max_supervoxels: int = _p(
        60,
        "Enclave size",
        "an unchanged region of at most this many supervoxels that changed ones enclose and "
        "the masks hold to them is changed too (mask methods)",
        "tuned (§8): after the solve, an unchanged region that changed supervoxels enclose "
        "(no edge joins it to another unchanged supervoxel) and the masks hold to them (at "
        "least half of its enclosing edges same-mask, `ENCLAVE_HELD_SHARE`) is changed too, "
        "up to this size (mask methods only). Chosen first on tuning seeds 0, 2 and 3 and one "
        "report-seed loss; re-decided this stop on the sensor tuning seeds 0 and 2 (generator "
        'v2, docs/ablations.md "Enclosed regions"): off is as good or better, so it is to be '
        "turned off at the next re-fit (the default stays 60 until the tuning runs, the "
        "confidence fit and the report are redone with it); 0: off",
        low=0,
        note="0: off",
    )
    split_by_masks: bool = _p(
        True,
        "Split by masks",
        "a grid object the masks hold in separate parts is split",
        "design (§8), measured on the tuning seed: a grid object that the method's masks hold "
        "in two or more separate parts is split into them",
    )
    split_min_supervoxels: int = _p(
        10,
        "Split part size",
        "supervoxels a part needs to be split off as an object of its own",
        "tuned (§8) on tuning seeds 0 and 2 with `split_score`: the size a part needs to be "
        "an object of its own (about 0.1 m²); 4 and 6 cut objects into fragments on seed 0, "
        "12 kept a real object joined on seed 2 (no block holds this sweep: `headless/tune.py "
        "--root out/bench_sensor_seed0 --grid split_min_supervoxels=4,6,10,12` re-makes it; "
        'the rule on and off: docs/ablations.md, "Split by masks")',
        low=1,
    )
    split_concave_deg: float = _p(
        25.0,
        "Split crease angle",
        "grid objects are also parted at concave creases sharper than this (an object where it stands on another)",
        "tuned (§8) on tuning seeds 0 and 2: a concave crease between supervoxels whose "
        "normals differ by more than this parts a grid object whatever the masks say (LCCP's "
        "convexity test, Stein et al. 2014); every angle from 15 to 30 raised `sam-depth`'s "
        "R@0.50 on both seeds alike, 10 lost recall on seed 2, 45 and 60 changed nothing "
        '(docs/ablations.md, "Concave creases and the standing rule"); 0 is off',
        low=0.0,
        high=180.0,
        high_open=True,
        unit="degrees",
        note="0: off",
    )
    split_min_standing: int = _p(
        5,
        "Standing part size",
        "a part standing on the rest (every edge leaving it goes down) is split off from this many supervoxels",
        "tuned (§8) on tuning seeds 0, 2 and 3 with `split_concave_deg` 25: a part that "
        "stands on the rest of its grid object (every edge leaving it goes down by more than "
        "1 cm, `STANDING_DROP`) is an object from this size, and the object it was lifted off "
        "keeps its score; it held or raised the R@0.25 of `sam-depth` and `sam-color` on "
        "every tuning seed (4: the same, 6: lost objects on seeds 0 and 3; docs/ablations.md, "
        '"Concave creases and the standing rule"); 0: off',
        low=0,
        note="0: off",
    )
    split_score: float = _p(
        0.15,
        "Split score factor",
        "score factor of objects split from one grid object (they rank lower)",
        "tuned (§8) on tuning seeds 0 and 2: score factor of every object cut out of a larger "
        "grid object; against 1 (no penalty) it raised `sam-depth`'s AP@0.25 on both seeds, "
        "more than 0.05 did, recall unchanged (docs/ablations.md, "
        '"Flood trim and split rank")',
        **_SHARE,
    )
    photo_gamma: float = _p(
        15.0,
        "Photo gamma",
        "photoconsistency weight gamma / (|ci - cj|^2 + 1), 0-255 colours",
        "design (Taneja's γ for 0–255 colours)",
        **_POSITIVE,
    )
    c2c_tau: float = _p(
        0.05,
        "C2C distance",
        "the c2c baseline's distance threshold",
        "design (the c2c baseline's distance)",
        unit="m",
        **_POSITIVE,
    )
    voxel: float = _p(
        0.10,
        "Object grid",
        "grid of the connected components that form objects",
        "paper (object grid)",
        unit="m",
        soft_max=0.5,
        step=0.005,
        **_POSITIVE,
    )
    min_vertices: int = _p(
        30,
        "Smallest object",
        "objects with fewer vertices are dropped",
        "tuned on the sensor tier (smallest object, every method; decimated scans hold ~30 vertices on a small object)",
        low=1,
    )
    pair_moves: bool = _p(
        True, "Pair moves", 'pair old and new places into "moved" objects', "design (moved-object pairing)"
    )
    min_confidence: float = _p(
        MIN_CONFIDENCE,
        "Confidence",
        "objects less likely than this to be a real change are not listed (kept in changes.json)",
        "chosen on tuning seeds by `make calibrate` (headless/calibrate.py), the operating "
        "point on the fitted confidence (`core/confidence.py`, issue 24)",
        low=0.0,
        high=1.0,
        note="0: list every detection",
        shown="`core/data/confidence.json`'s (0 without it)",
    )
    sam_mode: str = _p(
        "amg",
        "SAM masks",
        "amg (paper: automatic mask generator) | seeds (prompts at the seeds, much faster)",
        "paper (automatic mask generator); `seeds` prompts the decoder only at projected seed "
        'pixels (docs/sam.md, "Which mode")',
        choices=SAM_MODES,
    )
    sam_threads: int = _p(
        0,
        "SAM threads",
        "onnxruntime intra-op threads for SAM",
        "onnxruntime's default thread count",
        low=0,
        note="0: onnxruntime's default",
    )
    cache_dir: str = _p(
        "", "Mask cache", "mask cache folder (none: no cache)", "design (mask cache folder)", file="folder"
    )
    max_vertices: int = _p(
        3_000_000,
        "Largest scan",
        "larger scans are refused (decimate them first)",
        "design (larger scans are refused: decimate first)",
        low=3,
    )

    def validate(self, ui: bool = False) -> "DetectParams":
        """Check types, choices, ranges and the files the run will open, before any work.

        Raises InputError naming the parameter: by its flag (``--lam``), or with ``ui`` by
        the panel's label ("Potts weight"). Returns ``self``.
        """
        name = (lambda n: f"{spec(n).label} ({n})") if ui else flag
        for f in dataclasses.fields(self):  # the CLI and the UI hand in any type
            v = getattr(self, f.name)
            want = type(f.default)
            ok = isinstance(v, want) and (want is bool or not isinstance(v, bool))
            if want is float and isinstance(v, int) and not isinstance(v, bool):
                ok = True
            if not ok:
                raise InputError(None, f"{name(f.name)} must be {want.__name__}, not {v!r}")
        for f in dataclasses.fields(self):
            s, v = f.metadata["spec"], getattr(self, f.name)
            if s.choices and v not in s.choices:
                raise InputError(None, f"{name(f.name)} must be one of {', '.join(s.choices)}, not {v!r}")
            if (s.low is not None or s.high is not None) and not s.accepts(v):
                raise InputError(None, f"{name(f.name)} must {s.range_text()}, not {v!r}")
        check_render_memory(self.width, self.max_views)
        if self.segmenter == "sam" and not (self.sam_encoder and self.sam_decoder):
            raise InputError(None, "the SAM segmenter needs --sam-encoder and --sam-decoder ONNX files")
        # The files the run will open: refused now, not at the masks stage.
        for f in dataclasses.fields(self):
            s, v = f.metadata["spec"], getattr(self, f.name)
            if v and s.file == "onnx":
                check_onnx_file(v, name(f.name))
            elif v and s.file == "folder":
                check_writable_folder(v, name(f.name))
        return self


def flag(name: str) -> str:
    """The CLI flag of a DetectParams field."""
    return "--" + name.replace("_", "-")


def specs() -> dict:
    """{field name: :class:`Spec`} in the fields' order."""
    return {f.name: f.metadata["spec"] for f in dataclasses.fields(DetectParams)}


def spec(name: str) -> Spec:
    """The :class:`Spec` of one DetectParams field."""
    return DetectParams.__dataclass_fields__[name].metadata["spec"]


def default(name: str):
    """The default of one DetectParams field."""
    return DetectParams.__dataclass_fields__[name].default


def panel_limits(name: str) -> dict:
    """A Blender property's ``name``, ``description`` and limits (``min``, ``max``,
    ``soft_max``) for a DetectParams field: inside the valid range, an open bound moved in
    by the field's ``step`` (1 for an integer)."""
    s, d = spec(name), default(name)
    integer = isinstance(d, int) and not isinstance(d, bool)
    step = 1 if integer else s.step
    out = {"name": s.label, "description": s.help[:1].upper() + s.help[1:]}
    cast = int if integer else float
    if s.low is not None:
        out["min"] = cast(s.low + step if s.low_open else s.low)
    if s.high is not None:
        out["max"] = cast(s.high - step if s.high_open else s.high)
    if s.soft_max is not None:
        out["soft_max"] = cast(s.soft_max)
    return out


ONNX_MAGIC = frozenset((0x08, 0x12, 0x1A, 0x22, 0x28, 0x32, 0x3A, 0x42))
"""First bytes an ONNX file can start with: the protobuf key of one of ``ModelProto``'s
fields 1-8 (``ir_version``, which exporters write first, is 0x08)."""


def check_onnx_file(path, what: str = "model") -> None:
    """InputError unless ``path`` is a readable file that starts like an ONNX model."""
    p = Path(path)
    if not p.is_file():
        raise InputError(p, f"no such file ({what})" if not p.exists() else f"not a file ({what})")
    try:
        with open(p, "rb") as fh:
            head = fh.read(2)
    except OSError as e:
        raise InputError(p, f"cannot be read: {e.strerror} ({what})") from None
    if len(head) < 2 or head[0] not in ONNX_MAGIC:
        raise InputError(p, f"not an ONNX model file: no ONNX header ({what})")


def check_writable_folder(path, what: str = "folder") -> None:
    """InputError unless ``path`` is a writable folder or one its nearest existing parent
    lets this process create."""
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise InputError(p, f"not a folder ({what})")
        if not os.access(p, os.W_OK | os.X_OK):
            raise InputError(p, f"this folder cannot be written ({what})")
        return
    parent = p.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(p, f"cannot be created: {parent} cannot be written ({what})")


def check_frame_files(frames, scan_name: str) -> None:
    """InputError unless every image file ``frames`` name (colour, depth) is readable."""
    if frames is None:
        return
    for kind, paths in (("colour", frames.color_paths), ("depth", frames.depth_paths)):
        for path in paths or ():
            if not os.path.isfile(path):
                raise InputError(path, f"the {scan_name}'s {kind} frame is missing")
            if not os.access(path, os.R_OK):
                raise InputError(path, f"the {scan_name}'s {kind} frame cannot be read")


def available_memory() -> int:
    """Bytes of memory this machine can give a run now (MemAvailable; else all physical)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 1 << 62  # unknown: no bound


def check_render_memory(width: int, views: int, height: "int | None" = None) -> None:
    """Refuse a render size whose buffers would not fit in the memory available.

    Raises
    ------
    InputError : naming --width and --max-views, the memory they need and what there is.
    """
    height = height or max(8, round(width * 0.75))
    need = width * height * views * RENDER_BYTES_PER_PIXEL
    have = available_memory()
    if need > have:
        raise InputError(
            None,
            f"--width {width} with --max-views {views} needs about "
            f"{need / 2**30:.1f} GiB for the renders, and this machine has "
            f"{have / 2**30:.1f} GiB available: lower --width or --max-views",
        )
