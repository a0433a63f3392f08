"""The method end to end, as an orchestrator: it calls the stage modules in order, times
them and reports progress; the stages' logic lives in those modules.

One run is a :class:`Detection`. Its :meth:`Detection.steps` generator advances stage by
stage and yields ``(stage, fraction)`` so the Blender modal operator can show progress and
cancel (closing the generator stops the run; nothing is written by this module), and the
headless CLI can print progress. When the generator is exhausted ``Detection.result``
holds the :class:`~addon.core.detection_result.DetectionResult`. A finished run's later
stages run again, with other parameters, through the public stage API
:meth:`Detection.changed` and :meth:`Detection.objects` (``headless/tune.py``);
:meth:`Detection.poses` is the poses stage.

Stages (DESIGN.md §1, :data:`STAGES`; timings: :func:`timing_keys`), per scan of the pair:

0. check: the pair's sanity (units, overlap, size) and every frame image the run will
   read (the parameters and their files were checked by ``DetectParams.validate``;
   ``sanity.check_pair``);
1. poses: the rescan's frames (already in the reference frame) or coverage viewpoints
   (``viewpoints.render_poses``);
2. align: refine the rescan→reference alignment on the scans themselves (trimmed ICP,
   ``align.refine_alignment``);
3. supervoxels: VCCS on each scan's vertices, with the adjacency graph (``supervoxels.vccs``);
4. render: depth, colour (and triangle id) of both scans from the same poses (``rendering``);
5. seeds: render-and-compare in both directions, GHT threshold, back-projection
   (``seeds.compute_seeds``), less what the other scan's own views never saw free
   (``visibility.unseen_seeds``);
6. masks: 2D label maps on colour and/or depth images, projected onto supervoxels
   (``segmenters``, ``graph.mask_labels_per_supervoxel``, ``graph.mask_edge_weights``);
7. optimise: l0 cut pursuit, KL fidelity, Potts weight on same-mask edges
   (``optimise.optimise_changes``, ``optimise.fill_enclaves``);
8. objects: connected components of changed vertices on a 10 cm grid, split where the
   masks hold touching objects apart, scored, typed and given their evidence
   (``objects.scan_objects``), calibrated (``confidence.calibrate``) and paired
   (``pairing.pair_objects``).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from .detection_result import ChangeObject, DetectionResult
from .errors import InputError

# DetectParams and its metadata live in params.py; they are imported from here as well
# (re-exported: callers use pipeline.METHODS, RENDERERS, MAX_VIEWS and the like).
from .params import (  # noqa: F401
    MASK_WEIGHTS,
    MAX_VIEWS,
    MAX_WIDTH,
    METHODS,
    RENDER_BYTES_PER_PIXEL,
    RENDERERS,
    SAM_MODES,
    SEGMENTERS,
    VIEWPOINTS,
    DetectParams,
    available_memory,
    check_frame_files,
    check_render_memory,
    flag as _flag,
)
from .scan import Intrinsics, Scan

#: The mask kinds each mask method uses.
MASK_KINDS = {"sam-color": ("color",), "sam-depth": ("depth",), "sam-both": ("color", "depth")}
#: The stages :meth:`Detection.steps` yields, in order ("align" only with
#: ``refine_alignment``; "masks" and "optimise" only for the methods that use them).
STAGES = ("check", "poses", "align", "supervoxels", "render", "seeds", "masks", "optimise", "objects", "done")
#: The stages the mask, photo and seeds methods share and c2c does not run.
SHARED_STAGES = STAGES[STAGES.index("supervoxels") : STAGES.index("masks")]


def timing_keys(mask_kinds=("depth", "color")) -> list:
    """The keys of a result's ``timings`` (seconds per stage), in the order of
    :data:`STAGES`: "masks" is one key per mask kind ("masks_depth", ...), "done" has none
    (c2c's one key, "c2c", replaces the shared stages)."""
    keys = []
    for stage in STAGES[:-1]:
        keys += [f"masks_{kind}" for kind in mask_kinds] if stage == "masks" else [stage]
    return keys


def _float32_positions(scan: Scan) -> Scan:
    """``scan`` with its vertices rounded to float32 (a copy; the input stays as it is).

    Blender keeps mesh positions as float32, a file holds them to any precision: rounded
    here, the add-on and the command line compute on the same numbers. The difference is
    at most 0.24 um at 4 m, but it is enough to move a vertex across a VCCS voxel's edge,
    and on the demo pair that changed 1,540 changed vertices and one object.
    """
    rounded = scan.vertices.astype(np.float32).astype(np.float64)
    return scan if np.array_equal(rounded, scan.vertices) else dataclasses.replace(scan, vertices=rounded)


def _json_ready(value):
    """``value`` with numpy scalars and arrays turned into plain Python (for changes.json)."""
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


@dataclass
class _Side:
    """Everything computed for one scan of the pair."""

    name: str
    scan: Scan
    normals: np.ndarray = None
    sv: object = None  # Supervoxels
    depth: list = field(default_factory=list)
    color: list = field(default_factory=list)
    pixel_vertex: list = field(default_factory=list)
    seed: np.ndarray = None  # (n,) bool per vertex
    seed_unseen: np.ndarray = None  # vertex indices whose seed the other scan never saw
    sv_seed: np.ndarray = None  # (S,) bool: supervoxel holds seed vertices
    changed: np.ndarray = None  # (n,) bool per vertex
    value: np.ndarray = None  # (n,) float P(changed) per vertex


class Detection:
    """One change-detection run on a reference scan and a rescan.

    Parameters
    ----------
    reference : Scan
    rescan : Scan
        Already mapped into the reference frame (``ScanPair.rescan``), with its frames.
    params : DetectParams
    segmenter : object, optional
        A ready segmenter (``.name``, ``.params``, ``.segment(image)``); default: built
        from ``params``.
    log : callable(str), optional
        Receives one line per notable event (alignment correction, views used ...).
    """

    def __init__(
        self, reference: Scan, rescan: Scan, params: DetectParams | None = None, segmenter=None, log=None, methods=None
    ):
        self.params = (params or DetectParams()).validate()
        self.methods = list(methods or [self.params.method])
        for m in self.methods:
            if m not in METHODS:
                raise InputError(None, f"unknown method {m!r}; choose from {', '.join(METHODS)}")
        self.results: dict = {}
        self.reference, self.rescan = reference, rescan
        self.segmenter = segmenter
        self.log = log or (lambda msg: None)
        self.timings: dict = {}
        self.info: dict = {}
        self.alignment_correction = np.eye(4)
        self.result: DetectionResult | None = None
        self.sides: tuple = ()
        # Kept for explanations (addon/core/explain.py): per method, per scan, the
        # optimiser's OptimisationResult.
        self.optimisations: dict = {}
        self._method = None
        # The masks stage's result, per mask kind ("color", "depth"), per scan (reference,
        # rescan): a list of (S,) int64 mask labels per image (-1: no mask). Public: a sweep
        # may replace them before changed() (headless/benchmark/oracle.py).
        self.mask_labels: dict = {}
        # Per mask method, per scan: (E,) share of views putting each supervoxel edge in one mask.
        self._agreement: dict = {}
        # The seeds stage's SeedResult (per vertex: views that voted a seed, views that saw
        # it), read by the objects stage for each object's evidence (confidence.py).
        self._seed_result = None

    # -- helpers ---------------------------------------------------------------------
    def _timed(self, stage, t0):
        self.timings[stage] = self.timings.get(stage, 0.0) + time.perf_counter() - t0

    def poses(self):
        """The poses stage: ``(intrinsics, poses)`` both scans are rendered from, poses
        ``(V, 4, 4)`` camera-to-world in the reference frame (metres), chosen by
        :func:`~.viewpoints.render_poses` from ``params`` (viewpoints, width, max_views)."""
        from .viewpoints import render_poses

        p = self.params
        intr, poses, self._frame_index = render_poses(
            self.reference, self.rescan, self.rescan.frames, p.viewpoints, p.width, p.max_views
        )
        return intr, poses

    def _captured_color(self, view: int, intr: Intrinsics):
        """The rescan's captured colour image for render view ``view``, or None."""
        import cv2

        frames = self.rescan.frames
        if view >= len(self._frame_index) or frames is None or not frames.color_paths:
            return None
        path = frames.color_paths[self._frame_index[view]]
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(path, "cannot read this colour image")
        img = cv2.resize(img, (intr.width, intr.height), interpolation=cv2.INTER_AREA)
        return img[:, :, ::-1].copy()

    def _make_segmenter(self, intr: Intrinsics):
        if self.segmenter is None:
            from ..segmenters import make_segmenter

            p = self.params
            if p.segmenter == "sam":
                opts = {
                    "encoder": p.sam_encoder,
                    "decoder": p.sam_decoder,
                    "mode": p.sam_mode,
                    "threads": p.sam_threads,
                }
            else:  # the depth crease test needs the renders' focal length
                opts = {"depth": {"focal_px": float(intr.fx)}}
            self.segmenter = make_segmenter(p.segmenter, **opts)
        if self.params.cache_dir:
            from ..segmenters.cache import MaskCache

            cache = MaskCache(self.params.cache_dir)
            return lambda img, seeds=None: cache.get(self.segmenter, img, seeds)
        return lambda img, seeds=None: (
            self.segmenter.segment(img) if seeds is None else self.segmenter.segment(img, seeds)
        )

    # -- the run ---------------------------------------------------------------------
    def steps(self):
        """Run the detection; yields ``(stage, fraction)``. Sets ``self.result`` at the end.

        With several ``methods`` the shared stages (poses, alignment, supervoxels, renders,
        seeds, masks of each kind) run once and every method's result lands in
        ``self.results``; ``self.result`` is the first method's.
        """
        p = self.params
        t0 = time.perf_counter()
        yield "check", 0.0
        from .sanity import check_pair

        # Wrong units, no overlap, degenerate faces, too big: explained before any work.
        report = check_pair(self.reference, self.rescan, max_vertices=p.max_vertices, log=self.log)
        # Every image the run will read (the parameters' files were checked by validate()).
        for name, scan in (("reference", self.reference), ("rescan", self.rescan)):
            check_frame_files(scan.frames, name)
        self.reference, self.rescan = (_float32_positions(s) for s in report.cleaned(self.reference, self.rescan))
        self.info["input_notes"] = list(report.notes)
        self.info["overlap"] = float(report.overlap)
        self._timed("check", t0)

        t0 = time.perf_counter()
        yield "poses", 0.0
        intr, poses = self.poses()
        self.info["views"] = int(len(poses))
        self.info["render_size"] = [intr.width, intr.height]
        self._timed("poses", t0)

        if p.refine_alignment:
            yield "align", 0.0
            t0 = time.perf_counter()
            self._refine_alignment()
            poses = np.einsum("ij,njk->nik", self.alignment_correction, poses)
            self._timed("align", t0)

        self._views = (intr, poses)  # for masks computed later (changed())
        sides = ()
        if any(m != "c2c" for m in self.methods):
            sides = (_Side("reference", self.reference), _Side("rescan", self.rescan))
            self.sides = sides  # kept for diagnostics (seeds, supervoxels per scan)
            yield from self._supervoxels(sides)
            yield from self._render(sides, intr, poses)
            yield from self._seeds(*sides)

        self.mask_labels = {}
        self._mask_seconds = {}  # kind -> seconds its segmentation took
        for method in self.methods:
            timings = dict(self.timings)
            if method == "c2c":
                result = self._c2c(timings)
            else:
                yield from self._changed(method, sides, intr, poses, timings)
                yield "objects", 0.0
                t0 = time.perf_counter()
                result = self._objects(sides)
                timings["objects"] = time.perf_counter() - t0
            result.params = self._params_json(method)
            result.timings = timings
            self.results[method] = result
        self.result = self.results[self.methods[0]]
        yield "done", 1.0

    def _supervoxels(self, sides):
        from .normals import vertex_normals
        from .supervoxels import vccs

        p = self.params
        yield "supervoxels", 0.0
        t0 = time.perf_counter()
        for k, s in enumerate(sides):
            s.normals = vertex_normals(s.scan.vertices, s.scan.faces)
            s.sv = vccs(s.scan.vertices, s.scan.colors, s.normals, voxel=p.sv_voxel, seed=p.sv_seed, faces=s.scan.faces)
            yield "supervoxels", (k + 1) / 2
        self.info["supervoxels"] = {s.name: int(s.sv.n) for s in sides}
        self._timed("supervoxels", t0)

    def _changed(self, method, sides, intr, poses, timings):
        """Per side: which vertices changed under ``method`` (sets ``changed``, ``value``)."""
        from .optimise import optimise_changes, with_enclaves
        from .seeds import supervoxel_seeds

        p = self.params
        self._method = method  # the objects stage merges pieces with this method's masks
        for s in sides:
            s.sv_seed = supervoxel_seeds(s.sv.labels, s.seed, s.sv.n)
        if method == "seeds":
            for s in sides:  # the paper's ablation: seed supervoxels are the answer
                s.changed = s.sv_seed[s.sv.labels]
                s.value = np.where(s.changed, p.unary_seed, 0.0)
            return
        t0 = time.perf_counter()
        if method == "photo":
            from .graph import photo_weights

            weights = [photo_weights(s.sv.edges, s.sv.colors, p.photo_gamma) / p.lam for s in sides]
        else:
            kinds = MASK_KINDS[method]
            for kind in kinds:
                if kind not in self.mask_labels:
                    t1 = time.perf_counter()
                    self.mask_labels[kind] = yield from self._masks(kind, sides, intr, poses)
                    self._mask_seconds[kind] = time.perf_counter() - t1
                    t0 += self._mask_seconds[kind]
                # Every method that uses a mask kind is charged for it, computed or shared.
                timings["masks_" + kind] = self._mask_seconds[kind]
            from .graph import mask_edge_weights

            weights = []
            for k, s in enumerate(sides):
                per_image = [lab for kind in kinds for lab in self.mask_labels[kind][k]]
                w, agreement = mask_edge_weights(s.sv.edges, per_image, p.mask_weight)
                self._agreement.setdefault(method, {})[s.name] = agreement  # enclaves, objects
                weights.append(w)
        yield "optimise", 0.0
        for k, s in enumerate(sides):
            opt = optimise_changes(
                s.sv_seed,
                s.sv.edges,
                weights[k],
                node_weights=s.sv.sizes.astype(float),
                lam=p.lam,
                unary=(p.unary_seed, 1 - p.unary_seed),
                min_seed_share=p.min_seed_share,
                keep_seeds=p.keep_seeds,
                refine=p.refine_cut,
                trim_share=p.trim_share,
                log=lambda m, n=s.name: self.log(f"{n}: {m}"),
            )
            if opt.split_regions:
                self.info.setdefault("solver_split_regions", {})[s.name] = list(opt.split_regions)
            if method != "photo" and p.enclave_max_supervoxels > 0:
                # The solver's one value per component left out what it encloses (optimise.py).
                opt = with_enclaves(opt, s.sv.edges, self._agreement[method][s.name], p.enclave_max_supervoxels)
            s.changed = opt.changed[s.sv.labels]
            s.value = opt.value[s.sv.labels]
            self.optimisations.setdefault(method, {})[s.name] = opt
            yield "optimise", (k + 1) / 2
        timings["optimise"] = time.perf_counter() - t0

    # -- the public stage API: a finished run's later stages again ----------------------
    def changed(self, method: str) -> dict:
        """The optimise stage again, for ``method`` with the current ``params``, on a run
        whose shared stages are done (:meth:`steps` ran): per scan name, the ``(n,)`` bool
        changed vertices (also kept for :meth:`objects`). Masks not computed yet are.
        For parameter sweeps (``headless/tune.py``); ``c2c`` has no such stage."""
        if method == "c2c" or method not in METHODS:
            raise InputError(None, f"changed() is for the methods with an optimise stage, not {method!r}")
        intr, poses = self._views
        for _ in self._changed(method, self.sides, intr, poses, {}):
            pass
        return {s.name: s.changed for s in self.sides}

    def objects(self) -> DetectionResult:
        """The objects stage again, on the changed vertices of the last :meth:`changed` (or
        of :meth:`steps`' last method) with the current ``params``: the result without
        its params and timings."""
        return self._objects(self.sides)

    def mask_labels_for(self, method: str, side_name: str) -> list:
        """The per-image (S,) mask labels ``method`` used on one scan ([] if none)."""
        kinds = MASK_KINDS.get(method, ())
        k = [s.name for s in self.sides].index(side_name)
        return [lab for kind in kinds for lab in self.mask_labels.get(kind, [[], []])[k]]

    def _c2c(self, timings) -> DetectionResult:
        """The cloud-to-cloud baseline on the (aligned) scans; it renders nothing."""
        from .c2c import detect_c2c

        t0 = time.perf_counter()
        res = detect_c2c(
            self.reference,
            self.rescan,
            tau=self.params.c2c_tau,
            voxel=self.params.voxel,
            min_vertices=self.params.min_vertices,
        )
        for stage in SHARED_STAGES:  # c2c does not use them
            timings.pop(stage, None)
        timings["c2c"] = time.perf_counter() - t0
        return res

    def _refine_alignment(self):
        """Trimmed point-to-plane ICP of the rescan onto the reference (DESIGN.md §7)."""
        from .align import refine_alignment
        from .normals import vertex_normals

        ref = self.reference
        T, stats = refine_alignment(ref.vertices, vertex_normals(ref.vertices, ref.faces), self.rescan.vertices)
        self.alignment_correction = T
        self.info["alignment"] = _json_ready(stats)
        if stats.get("accepted"):
            self.log(
                f"alignment refined: {stats.get('translation_m', 0) * 100:.1f} cm, "
                f"{stats.get('rotation_deg', 0):.2f} deg"
            )
        else:  # identity: the given alignment is kept
            self.log(f"alignment kept as given (refinement rejected: {stats.get('reason') or 'no reason given'})")
        self.rescan = self.rescan.transformed(T)

    def _render(self, sides, intr, poses):
        from .projection import pixel_vertices_from_tri
        from .rendering import make_renderer

        n = len(poses)
        for k, s in enumerate(sides):
            t0 = time.perf_counter()
            with make_renderer(self.params.renderer, s.scan, intr) as renderer:
                for i, pose in enumerate(poses):
                    view = renderer.render(pose)
                    s.depth.append(view.depth)
                    s.color.append(view.color)
                    # Both backends return the triangle per pixel: exact ownership, no
                    # search radius (a nearest-vertex cut-off loses most pixels of a
                    # decimated mesh's large triangles).
                    s.pixel_vertex.append(
                        pixel_vertices_from_tri(view.tri_id, view.depth, intr, pose, s.scan.vertices, s.scan.faces)
                    )
                    if i % 4 == 3:
                        self._timed("render", t0)
                        yield "render", (k * n + i + 1) / (2 * n)
                        t0 = time.perf_counter()
            self._timed("render", t0)

    def _seeds(self, ref, res):
        from .seeds import compute_seeds
        from .visibility import unseen_seeds

        yield "seeds", 0.0
        t0 = time.perf_counter()
        sr = compute_seeds(
            np.stack(ref.depth),
            np.stack(res.depth),
            np.stack(ref.pixel_vertex),
            np.stack(res.pixel_vertex),
            ref.scan.n_vertices,
            res.scan.n_vertices,
            min_diff=self.params.seed_threshold,
            min_view_share=self.params.seed_view_share,
        )
        ref.seed, res.seed = sr.ref_seed, sr.rescan_seed
        self._seed_result = sr
        # "Never seen" is not "empty": a seed says the *other* scan is empty there, which
        # only that scan's own cameras can tell (addon/core/visibility.py).
        p, unseen = self.params, {}
        for side, other in ((res, ref), (ref, res)):
            dropped = unseen_seeds(side.seed, side.scan.vertices, other.scan, p.renderer, p.seen_margin)
            if dropped is None:
                self.log(
                    f"the {other.name} has no poses: its coverage is unknown, so seeds where it has no surface are kept"
                )
                continue
            side.seed_unseen = dropped
            side.seed[dropped] = False
            unseen[side.name] = int(len(dropped))
        self.info["seeds_dropped_unseen"] = unseen
        self.info["seed_vertices"] = {"reference": int(ref.seed.sum()), "rescan": int(res.seed.sum())}
        self.info["seed_threshold_m"] = float(sr.threshold)
        self._timed("seeds", t0)

    def _masks(self, kind, sides, intr, poses):
        """Segment every view of both scans (``kind`` = "color" or "depth") and give each
        supervoxel its most frequent mask per image. Returns, per side, a list of (S,)
        int64 arrays (-1 = no mask)."""
        from .graph import mask_labels_per_supervoxel

        segment = self._make_segmenter(intr)
        # Seed-prompted SAM prompts each view at its seed pixels (the seeds are known here).
        with_seeds = getattr(self.segmenter, "wants_seeds", False)
        n = len(poses)
        out = []
        for k, s in enumerate(sides):
            per_image = []
            for i in range(n):
                if kind == "depth":
                    image = s.depth[i]
                else:  # the rescan's own photos where it has them (DESIGN.md §1)
                    image = self._captured_color(i, intr) if s.name == "rescan" else None
                    image = s.color[i] if image is None else image
                seeds = None
                if with_seeds:
                    pv = s.pixel_vertex[i]
                    seeds = (pv >= 0) & s.seed[np.maximum(pv, 0)]
                per_image.append(
                    mask_labels_per_supervoxel(s.sv.labels, s.pixel_vertex[i], segment(image, seeds), s.sv.n)
                )
                if i % 4 == 3:
                    yield "masks", (k * n + i + 1) / (2 * n)
            out.append(per_image)
        self.info["segmenter"] = {
            "name": self.segmenter.name,
            "params": self.segmenter.params,
            **({"runtime": self.segmenter.runtime} if hasattr(self.segmenter, "runtime") else {}),
        }
        return out

    def _objects(self, sides) -> DetectionResult:
        """The objects stage: every side's changed vertices as scored, typed objects
        (:func:`~.objects.scan_objects`), calibrated (:func:`~.confidence.calibrate`) and
        paired into moves (:func:`~.pairing.pair_objects`)."""
        from .confidence import calibrate
        from .objects import scan_objects

        p = self.params
        objects = []
        sr = self._seed_result
        for k, s in enumerate(sides):
            # What each object is made of, for the confidence (addon/core/evidence.py).
            zeros = np.zeros(s.scan.n_vertices, np.int32)
            votes = zeros if sr is None else (sr.ref_votes if s.name == "reference" else sr.rescan_votes)
            seen = zeros if sr is None else (sr.ref_seen if s.name == "reference" else sr.rescan_seen)
            found = scan_objects(
                s.scan.vertices,
                s.scan.faces,
                s.changed,
                s.seed,
                votes,
                seen,
                sides[1 - k].scan.vertices if len(sides) == 2 else np.zeros((0, 3)),
                s.sv,
                self._agreement.get(self._method, {}).get(s.name),
                voxel=p.voxel,
                min_vertices=p.min_vertices,
                split=p.split_by_masks,
                split_concave_deg=p.split_concave_deg,
                split_min_supervoxels=p.split_min_supervoxels,
                split_min_standing=p.split_min_standing,
                split_score=p.split_score,
            )
            for idx, score, evidence in found:
                pts = s.scan.vertices[idx]
                objects.append(
                    ChangeObject(
                        id=len(objects) + 1,
                        scan=s.name,
                        type="added" if s.name == "rescan" else "removed",
                        vertex_indices=idx,
                        score=score,
                        bbox_min=pts.min(0),
                        bbox_max=pts.max(0),
                        centroid=pts.mean(0),
                        evidence=evidence,
                    )
                )
        calibrate(objects, self._method, p.min_confidence)
        labels = {s.name: np.full(s.scan.n_vertices, -1, dtype=np.int32) for s in sides}
        scores = {s.name: np.zeros(s.scan.n_vertices, dtype=np.float32) for s in sides}
        for o in objects:  # per vertex: its object's id and confidence (objects are disjoint)
            labels[o.scan][o.vertex_indices] = o.id
            scores[o.scan][o.vertex_indices] = o.score
        if p.pair_moves and objects:
            # Old and new places of the same object become one "moved" pair (issue 7), from
            # places confident on their own only: two noise blobs of similar shape are not a
            # move. Unlisted places stay what they are.
            from .pairing import pair_objects

            listed = [o for o in objects if o.listed]
            paired = iter(pair_objects(self.reference, self.rescan, listed) if listed else [])
            objects = [next(paired) if o.listed else o for o in objects]
        return DetectionResult(self.reference.id, self.rescan.id, objects, labels, scores, params={}, timings={})

    def _params_json(self, method) -> dict:
        d = dataclasses.asdict(self.params)
        d["method"] = method
        d["alignment_correction"] = [float(x) for x in self.alignment_correction.reshape(-1)]
        d.update(_json_ready(self.info))
        return d

    def run(self) -> DetectionResult:
        """Run to the end without progress reporting."""
        for _ in self.steps():
            pass
        return self.result
