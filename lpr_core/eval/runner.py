"""`lpr eval`: every method on the same data in one run, by two protocols, with the time each method takes.

    results = evaluate(EvalConfig(models=("fgf_net",), data=("../shared/data/real/kitti_odometry/sequences",)))
    write_report(results, out_dir)   # lpr_core.eval.report: results.md, results.json, PNG plots

Methods: each learned model of `models` (its shipped checkpoint, a `checkpoints` file, or `none`) and its untrained
network, both with the model's node parameters (config/<model>.yaml) updated by `params` (e.g. yaw_views); always
Scan Context (with its own column-shift distance), a range-height histogram of each distinct preprocessing the models
use (Scan Context's when there is no learned model) and MapClosures (lpr_core.eval.baselines).
Descriptors go through the models' own prepare() and the PreparedCache, learned ones through
lpr_core.train.trainer.describe_sequence, exactly as in training validation.

Datasets: each `data` entry is one dataset; `A+B` joins several specs into one (e.g. KITTI sequences, or two
sessions of one place). Per dataset:
- loop closure (LoGG3D-Net protocol, lpr_core.eval.metrics.loop_closure_pr) on every sequence with revisits:
  top-1 among scans older than the exclusion window, true within tp_m, false beyond fp_m; F1max and recall@1
  are the means over those sequences;
- retrieval (PointNetVLAD protocol, retrieval_recall): where a group holds several runs, every run's scans query
  every other run of the group (AR@N averaged over the run pairs); otherwise, with several sequences (or a
  retrieval_exclude_s), every scan queries all the others ("leave-one-out"; other groups are distractors, and
  scans of its own sequence within retrieval_exclude_s are left out of its database). True within retrieval_m;
  also within each of more_retrieval_m, from the same distances (AR@1 and AR@1% per radius: Figures.ar1_at_m);
- ms/scan: preprocessing + descriptor of one scan at batch 1, the median over the first timing_scans scans
  (file reading excluded); MapClosures: its whole pipeline over the sequence divided by its scans.
"""

from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from lpr_core.datasets.base import PlaceSequence, open_dataset
from lpr_core.datasets.cache import PreparedCache, default_cache_root
from lpr_core.errors import ConfigError
from lpr_core.eval.baselines import NO_MATCH_DISTANCE, RangeHeightHistogram, map_closures_sequence
from lpr_core.eval.metrics import loop_closure_pr, pairwise_distances, retrieval_recall
from lpr_core.geometry import pose_yaw
from lpr_core.models.base import DescriptorModel

GROUP_OFFSET_M = 1e7  # pooled retrieval: groups are moved this far apart so that no position matches across them
REFERENCE = "scan_context"
MAP_CLOSURES = "map_closures"
MAX_STEP_M = 5.0  # MapClosures needs consecutive scans (KISS-ICP odometry): no step between scans larger than this


@dataclass(frozen=True)
class EvalConfig:
    models: tuple[str, ...] = ()
    data: tuple[str, ...] = ()
    checkpoints: dict[str, str] = field(default_factory=dict)  # model -> checkpoint file, or "none"
    params: dict[str, dict[str, Any]] = field(default_factory=dict)  # model ("" every learned one) -> node parameters
    poses: str = "gt"  # where bags' poses come from (lpr_core.datasets.bag.set_default_poses)
    data_options: dict[str, dict[str, Any]] = field(default_factory=dict)  # per source, as open_dataset takes them
    exclusion_window_s: float = 30.0
    tp_m: float = 3.0
    fp_m: float = 20.0
    retrieval_m: float = 25.0
    more_retrieval_m: tuple[float, ...] = ()  # further radii scored from the same distances (AR@1, AR@1% each)
    retrieval_exclude_s: float = 0.0
    max_n: int = 25
    timing_scans: int = 20
    map_closures: bool = True
    map_closures_map_m: float = 100.0
    num_threads: int = 2

    def __post_init__(self) -> None:
        if not self.data:
            raise ConfigError("lpr eval needs at least one --data SPEC")
        if not 0 < self.tp_m < self.fp_m:
            raise ConfigError(f"need 0 < tp_m < fp_m, got {self.tp_m}, {self.fp_m}")
        if self.exclusion_window_s < 0 or min(self.retrieval_radii) <= 0 or self.max_n < 1 or self.timing_scans < 1:
            raise ConfigError("exclusion window >= 0, retrieval radii > 0, max_n >= 1 and timing_scans >= 1 are required")

    @property
    def retrieval_radii(self) -> tuple[float, ...]:
        """retrieval_m first (the AR@N curve's), then the further radii, each once."""
        return tuple(dict.fromkeys((self.retrieval_m, *self.more_retrieval_m)))


@dataclass
class Method:
    """One column of the comparison: a descriptor model, or MapClosures (model None)."""

    name: str
    model: DescriptorModel | None
    note: str = ""


@dataclass
class Dataset:
    label: str
    specs: list[str]
    sequences: list[PlaceSequence]

    @property
    def retrieval_mode(self) -> str:
        groups = [s.group for s in self.sequences]
        return "runs" if any(groups.count(g) > 1 for g in set(groups)) else "leave-one-out"


@dataclass
class Figures:
    """One method on one dataset; None where a protocol does not apply (no revisits, one sequence, skipped)."""

    method: str
    dataset: str
    f1_max: float | None = None
    recall_at_1: float | None = None
    reverse_recall_at_1: float | None = None  # R@1 of the revisits driven the other way (sequences that have them)
    separation: float | None = None  # P(a true top-1 nearer than a false one), mean over the sequences (metrics)
    threshold: float | None = None  # the descriptor distance reaching F1max (first sequence with revisits)
    ar1: float | None = None
    ar1_percent: float | None = None
    recall_at_n: list[float] = field(default_factory=list)
    ar1_at_m: dict[str, list[float]] = field(default_factory=dict)  # each further radius ("3") -> [AR@1, AR@1%]
    ms_per_scan: float | None = None
    pr_curves: dict[str, dict[str, list[float]]] = field(default_factory=dict)  # sequence -> precision, recall
    per_sequence: dict[str, dict[str, float]] = field(default_factory=dict)
    note: str = ""


@dataclass
class EvalResults:
    config: EvalConfig
    datasets: list[Dataset]
    methods: list[Method]
    figures: list[Figures]
    wall_s: float = 0.0
    command: str = ""

    def figure(self, method: str, dataset: str) -> Figures:
        return next(f for f in self.figures if f.method == method and f.dataset == dataset)

    def to_json(self) -> dict[str, Any]:
        return {
            "command": self.command,
            "wall_s": round(self.wall_s, 1),
            "config": asdict(self.config),
            "datasets": [{"label": d.label, "specs": d.specs, "retrieval_mode": d.retrieval_mode,
                          "sequences": [{"name": s.name, "group": s.group, "scans": len(s), "description": s.describe()}
                                        for s in d.sequences]} for d in self.datasets],
            "methods": [{"name": m.name, "note": m.note} for m in self.methods],
            "figures": [asdict(f) for f in self.figures],
        }


# --- methods -----------------------------------------------------------------------------------------------------------
def build_methods(config: EvalConfig) -> list[Method]:
    """Scan Context, each learned model (trained, when a checkpoint is there) and its untrained network, a histogram
    per distinct preprocessing, MapClosures."""
    from lpr_core.config import load_detector_config
    from lpr_core.models import load_model

    unknown = set(config.params) - set(config.models) - {""}
    if unknown:
        raise ConfigError(f"parameters for {', '.join(sorted(unknown))}, which --models does not name")

    def overrides(name: str) -> dict[str, Any]:
        return {**config.params.get("", {}), **config.params.get(name, {})} if name != REFERENCE else {}

    def load(name: str, checkpoint: str) -> DescriptorModel:
        detector = load_detector_config(None, name, {**overrides(name), "checkpoint": checkpoint,
                                                     "num_threads": config.num_threads})
        return load_model(detector, warn=lambda text: None)

    def with_params(note: str, name: str) -> str:
        return note + "".join(f", {key}={value}" for key, value in overrides(name).items())

    methods = [Method(REFERENCE, load(REFERENCE, ""))]
    learned: list[DescriptorModel] = []
    for name in dict.fromkeys(config.models):
        if name == REFERENCE:
            continue
        checkpoint = config.checkpoints.get(name, "")
        untrained = load(name, "none")
        if not untrained.needs_checkpoint:
            raise ConfigError(f"model {name} is training-free; lpr eval always runs {REFERENCE} and {MAP_CLOSURES}")
        if checkpoint != "none":
            try:
                note = with_params(f"checkpoint {checkpoint or 'shipped'}", name)
                methods.append(Method(name, load(name, checkpoint), note))
            except ConfigError as exc:
                methods.append(Method(name, None, f"not evaluated: {exc}"))
        methods.append(Method(f"{name} (untrained)", untrained, with_params("seeded initial weights", name)))
        learned.append(untrained)
    for model in _distinct_preprocessing(learned) or [methods[0].model]:
        assert model is not None
        histogram = RangeHeightHistogram(RangeHeightHistogram.Params(), model.preprocessing)
        methods.append(Method(f"histogram ({model.name} input)", histogram, "range x height of the preprocessed points"))
    if config.map_closures:
        methods.append(Method(MAP_CLOSURES, None, f"local maps every {config.map_closures_map_m:g} m (KISS-ICP odometry)"))
    return methods


def _distinct_preprocessing(models: list[DescriptorModel]) -> list[DescriptorModel]:
    seen: dict[str, DescriptorModel] = {}
    for m in models:
        seen.setdefault(m.preprocessing.digest(), m)
    return list(seen.values())


# --- descriptors and distances -----------------------------------------------------------------------------------------
def describe(model: DescriptorModel, cache: PreparedCache, sequence: PlaceSequence, progress: bool = False) -> np.ndarray:
    """Descriptors of every scan through the prepared cache (filled first, with a progress bar); learned models
    through the trainer's describe_sequence."""
    from lpr_core.models.torch_model import TorchDescriptorModel
    from lpr_core.train.trainer import describe_sequence

    for i in tqdm(range(len(sequence)), desc=f"preparing {sequence.name[-40:]}", unit="scan", file=sys.stderr,
                  disable=not progress, dynamic_ncols=True, leave=False):
        cache.get(sequence, i)
    if isinstance(model, TorchDescriptorModel):
        return describe_sequence(model, cache, sequence)
    return np.stack([model.describe([cache.get(sequence, i)])[0] for i in range(len(sequence))])


def distance_matrix(model: DescriptorModel, a: np.ndarray, b: np.ndarray | None = None, chunk: int = 256) -> np.ndarray:
    """Model distances between descriptor sets (Q x M; b None: a against itself, symmetric). L2 models in one
    matrix product; others (Scan Context's column-shift distance) row by row through model.distance()."""
    from lpr_core.models.torch_model import TorchDescriptorModel

    if isinstance(model, TorchDescriptorModel | RangeHeightHistogram):
        flat_a = a.reshape(len(a), -1)
        return pairwise_distances(flat_a, flat_a if b is None else b.reshape(len(b), -1))
    if b is None:  # symmetric: each row against the earlier ones, mirrored
        out = np.zeros((len(a), len(a)))
        for i in range(1, len(a)):
            out[i, :i] = _rows(model, a[i], a[:i], chunk)
        return out + out.T
    return np.stack([_rows(model, q, b, chunk) for q in a]) if len(a) else np.zeros((0, len(b)))


def _rows(model: DescriptorModel, query: np.ndarray, candidates: np.ndarray, chunk: int) -> np.ndarray:
    return np.concatenate([model.distance(query, candidates[k:k + chunk])[0] for k in range(0, len(candidates), chunk)])


def time_per_scan(model: DescriptorModel, sequence: PlaceSequence, scans: int) -> float:
    """Median milliseconds of prepare() + describe() of one scan (batch 1, after one warm-up), file reading excluded."""
    count = min(scans, len(sequence))
    loaded = [sequence.scan(i) for i in range(count)]
    model.describe([model.prepare(loaded[0])])
    times = []
    for scan in loaded:
        t0 = time.perf_counter()
        model.describe([model.prepare(scan)])
        times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(times))


# --- protocols ---------------------------------------------------------------------------------------------------------
def open_data(config: EvalConfig) -> list[Dataset]:
    """The datasets of config.data ('A+B' joins specs into one dataset)."""
    from lpr_core.datasets.bag import set_default_poses

    set_default_poses(config.poses)
    datasets = []
    for entry in config.data:
        specs = [s for s in entry.split("+") if s]
        sequences = [seq for spec in specs for seq in open_dataset(spec, "gt", config.data_options)]
        if not sequences:
            raise ConfigError(f"data {entry!r} holds no sequence")
        datasets.append(Dataset(_label(specs), specs, sequences))
    return datasets


def _label(specs: list[str]) -> str:
    names = [Path(s.rstrip("/")).name or s for s in specs]
    return names[0] if len(names) == 1 else f"{names[0]}+{len(names) - 1} more"


def loop_closure(figures: Figures, sequences: list[PlaceSequence], distances: list[np.ndarray], config: EvalConfig,
                 unreported: float | None = None) -> None:
    """Fill the loop-closure figures: means over the sequences that have revisits. `unreported`: the distance that
    marks a scan without a candidate (MapClosures); PR points at or beyond it are dropped, so such scans count as
    never reported (R@1 = the recall of the last point left, as for descriptors at their largest threshold)."""
    scores, reverse, separation = [], [], []
    for seq, d in zip(sequences, distances, strict=True):
        r = loop_closure_pr(np.zeros((len(seq), 1)), seq.positions, seq.stamps_ns, config.exclusion_window_s,
                            config.tp_m, config.fp_m, distance=d, yaw=np.array([pose_yaw(T) for T in seq.poses]),
                            no_match=np.inf if unreported is None else unreported)
        precision, recall, thresholds = r.precision, r.recall, r.thresholds
        f1_max, recall_at_1, threshold = r.f1_max, r.recall_at_1, r.threshold_at_f1_max
        if unreported is not None:
            keep = thresholds < unreported
            precision, recall, thresholds = precision[keep], recall[keep], thresholds[keep]
            f1 = np.where(precision + recall > 0, 2 * precision * recall / np.maximum(precision + recall, 1e-12), 0.0)
            best = int(np.argmax(f1)) if len(f1) else -1
            f1_max = float(f1[best]) if best >= 0 else 0.0
            threshold = float(thresholds[best]) if best >= 0 else float("nan")
            recall_at_1 = float(recall[-1]) if len(recall) else 0.0
        figures.per_sequence[seq.name] = {"revisits": r.revisits, "f1_max": f1_max, "recall_at_1": recall_at_1,
                                          "threshold": threshold, "reverse_revisits": r.reverse_revisits,
                                          "reverse_recall_at_1": r.reverse_recall_at_1, "separation": r.separation}
        if r.separation is not None and unreported is None:
            separation.append(r.separation)
        if r.reverse_recall_at_1 is not None:
            reverse.append(r.reverse_recall_at_1)
        if r.revisits:
            scores.append((f1_max, recall_at_1, threshold))
            figures.pr_curves[seq.name] = {"precision": precision.tolist(), "recall": recall.tolist()}
    if scores:
        figures.f1_max = float(np.mean([s[0] for s in scores]))
        figures.recall_at_1 = float(np.mean([s[1] for s in scores]))
        figures.threshold = float(scores[0][2])
    if reverse:
        figures.reverse_recall_at_1 = float(np.mean(reverse))
    if separation:
        figures.separation = float(np.mean(separation))


def retrieval(figures: Figures, dataset: Dataset, block: Any, config: EvalConfig) -> None:
    """Fill AR@1, AR@1% and the AR@N curve within retrieval_m, and AR@1 / AR@1% within each further radius;
    block(a, b) gives the distances between sequences a and b."""
    for k, radius in enumerate(config.retrieval_radii):
        scored = _retrieval_within(dataset, block, config, radius)
        if scored is None:  # no query has a true match this close (or retrieval does not apply)
            continue
        curve, at_1_percent = scored
        if k == 0:
            figures.recall_at_n = [float(v) for v in curve]
            figures.ar1 = float(curve[0])
            figures.ar1_percent = float(at_1_percent)
        else:
            figures.ar1_at_m[f"{radius:g}"] = [float(curve[0]), float(at_1_percent)]


def _retrieval_within(dataset: Dataset, block: Any, config: EvalConfig, radius: float) -> tuple[np.ndarray, float] | None:
    """The AR@1..max_n curve and AR@1% with a true match within `radius`; None where retrieval does not apply."""
    seqs = dataset.sequences
    if dataset.retrieval_mode == "runs":
        results = []
        for a, qa in enumerate(seqs):
            for b, db in enumerate(seqs):
                if a != b and qa.group == db.group:
                    r = retrieval_recall(np.zeros((len(qa), 1)), qa.positions, np.zeros((len(db), 1)), db.positions,
                                         radius, config.max_n, distance=block(a, b))
                    if r.queries:
                        results.append(r)
        if not results:
            return None
        curve = np.mean([_padded(r.recall_at, config.max_n) for r in results], axis=0)
        return curve, float(np.mean([r.recall_at_1_percent for r in results]))
    if len(seqs) < 2 and config.retrieval_exclude_s <= 0:
        return None
    groups = {g: k for k, g in enumerate(dict.fromkeys(s.group for s in seqs))}
    offsets = [np.array([GROUP_OFFSET_M * groups[s.group], 0.0, 0.0]) for s in seqs]
    positions = np.concatenate([s.positions + offset for s, offset in zip(seqs, offsets, strict=True)])
    stamps = np.concatenate([s.stamps_ns * 1e-9 for s in seqs])
    owner = np.concatenate([np.full(len(s), k) for k, s in enumerate(seqs)])
    d = np.block([[block(a, b) for b in range(len(seqs))] for a in range(len(seqs))])
    hits, hit_pct, counted = np.zeros(config.max_n), 0.0, 0
    for q in range(len(positions)):
        database = np.flatnonzero((np.arange(len(positions)) != q) &
                                  ~((owner == owner[q]) & (np.abs(stamps - stamps[q]) <= config.retrieval_exclude_s)))
        if not len(database):
            continue
        r = retrieval_recall(np.zeros((1, 1)), positions[q:q + 1], np.zeros((len(database), 1)), positions[database],
                             radius, config.max_n, distance=d[q:q + 1, database])
        if r.queries:
            counted += 1
            hits += _padded(r.recall_at, config.max_n)
            hit_pct += r.recall_at_1_percent
    return (hits / counted, hit_pct / counted) if counted else None


def _padded(curve: np.ndarray, n: int) -> np.ndarray:
    """An AR@1..k curve extended to 1..n (a database smaller than n: recall stays at its last value)."""
    curve = np.asarray(curve, np.float64)
    return np.concatenate([curve, np.full(n - len(curve), curve[-1] if len(curve) else 0.0)])[:n]


def short_name(sequence: PlaceSequence) -> str:
    """A sequence's name for tables: its source and the last two parts of its path (names are full cache keys)."""
    source, _, rest = sequence.name.partition(":")
    path = rest.split("#")[0]
    return f"{source}:{'/'.join(Path(path).parts[-2:])}" if "/" in path else sequence.name


def describe_short(sequence: PlaceSequence) -> str:
    """PlaceSequence.describe() with the short name."""
    text = sequence.describe()
    return short_name(sequence) + (text[len(sequence.name):] if text.startswith(sequence.name) else f" ({text})")


def _continuity_problem(sequence: PlaceSequence) -> str:
    """Why MapClosures cannot run on a sequence ('' when it can): it needs consecutive scans for its odometry."""
    if len(sequence) < 2:
        return "a single scan"
    steps = np.linalg.norm(np.diff(sequence.positions, axis=0), axis=1)
    k = int(np.argmax(steps))
    if steps[k] > MAX_STEP_M:
        return f"not consecutive scans ({steps[k]:.1f} m between scans {k} and {k + 1}; KISS-ICP needs < {MAX_STEP_M:g} m)"
    return ""


# --- the run -----------------------------------------------------------------------------------------------------------
def evaluate(config: EvalConfig, progress: bool = True, cache_root: Path | None = None, command: str = "") -> EvalResults:
    """Every method on every dataset of `config` (see the module docstring)."""
    started = time.monotonic()
    datasets = open_data(config)
    methods = build_methods(config)
    root = cache_root or default_cache_root()
    figures = []
    for dataset in datasets:
        for method in methods:
            fig = Figures(method.name, dataset.label)
            if method.name == MAP_CLOSURES:
                _run_map_closures(fig, dataset, config, progress)
            elif method.model is None:
                fig.note = method.note
            else:
                _run_descriptor(fig, method.model, dataset, config, PreparedCache(root, method.model), progress)
            figures.append(fig)
            if progress:
                print(f"{dataset.label}: {_summary(fig)}", file=sys.stderr)
    return EvalResults(config, datasets, methods, figures, time.monotonic() - started, command)


def _run_descriptor(fig: Figures, model: DescriptorModel, dataset: Dataset, config: EvalConfig, cache: PreparedCache,
                    progress: bool) -> None:
    usable = [s for s in dataset.sequences if s.has_camera or not model.needs_camera]
    if len(usable) < len(dataset.sequences):
        fig.note = f"{len(dataset.sequences) - len(usable)} sequence(s) without camera images skipped (the model needs them)"
        if not usable:
            return
    from lpr_core.models.torch_model import AUTO_VIEWS, TorchDescriptorModel

    sub = Dataset(dataset.label, dataset.specs, usable)
    auto = isinstance(model, TorchDescriptorModel) and model.yaw_views_setting == AUTO_VIEWS
    if auto:
        model.set_yaw_views(AUTO_VIEWS)  # yaw_views 0 chooses again for each dataset's sensor (its first scan)
    descriptors = [describe(model, cache, s, progress) for s in usable]
    if auto:
        fig.note = "; ".join(filter(None, [fig.note, f"yaw_views 0 chose {model.yaw_views}"]))
    blocks: dict[tuple[int, int], np.ndarray] = {}

    def block(a: int, b: int) -> np.ndarray:
        if (a, b) not in blocks:
            if a == b:
                blocks[a, b] = distance_matrix(model, descriptors[a])
            elif (b, a) in blocks:
                blocks[a, b] = blocks[b, a].T
            else:
                blocks[a, b] = distance_matrix(model, descriptors[a], descriptors[b])
        return blocks[a, b]

    loop_closure(fig, usable, [block(k, k) for k in range(len(usable))], config)
    retrieval(fig, sub, block, config)
    fig.ms_per_scan = time_per_scan(model, usable[0], config.timing_scans)


def _run_map_closures(fig: Figures, dataset: Dataset, config: EvalConfig, progress: bool) -> None:
    runnable, skipped, outcomes = [], [], []
    for seq in dataset.sequences:
        problem = _continuity_problem(seq)
        if problem:
            skipped.append(f"{short_name(seq)}: {problem}")
            continue
        runnable.append(seq)
        outcomes.append(map_closures_sequence(seq, config.map_closures_map_m, config.exclusion_window_s, config.tp_m,
                                              progress))
    if runnable:
        loop_closure(fig, runnable, [o.distance for o in outcomes], config, unreported=NO_MATCH_DISTANCE)
        for seq, outcome in zip(runnable, outcomes, strict=True):
            fig.per_sequence[seq.name].update(maps=outcome.maps, closures=outcome.closures)
        fig.ms_per_scan = 1000.0 * sum(o.seconds for o in outcomes) / sum(len(s) for s in runnable)
    notes = ["sequences only (no retrieval)"] + (["skipped " + "; ".join(skipped)] if skipped else [])
    fig.note = "; ".join(notes)


def _summary(fig: Figures) -> str:
    def show(v: float | None) -> str:
        return "-" if v is None else f"{v:.3f}"

    more = "".join(f", AR@1 within {m} m {show(v[0])}" for m, v in fig.ar1_at_m.items())
    return (f"{fig.method}: F1max {show(fig.f1_max)}, R@1 {show(fig.recall_at_1)}, AR@1 {show(fig.ar1)}, "
            f"AR@1% {show(fig.ar1_percent)}{more}, {show(fig.ms_per_scan)} ms/scan {fig.note}")
