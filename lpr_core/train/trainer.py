"""The trainer: in-batch mining over pose-labelled sequences, the paper's loss, resumable checkpoints.

    result = train(TrainConfig(...), out_dir)     # OUT/<model>.pt (+ .json sidecar), OUT/state.pt, OUT/log.csv, OUT/curves.png

Every epoch ends with a validation on the held-out sequences (loop-closure recall@1, F1max and the threshold
reaching it, which becomes the checkpoint's calibrated `distance_threshold`); the untrained network is validated
first (epoch 0 of the log). OUT/<model>.pt is the best validated epoch so far (by recall@1 + F1max), not the last:
the loss keeps falling after a model stops generalising. OUT/state.pt is the last epoch, to resume. A run that is stopped
(Ctrl-C, the time budget, a crash) resumes from OUT/state.pt at its next start with the same command. The time budget
counts training steps and each epoch's validation (not the sample preparation before them). Inputs go through the
model's own prepare() and to_tensors(), exactly as at inference; prepared samples are cached on disk.
Validation runs at the node's yaw_views, or at config.validation_yaw_views, and then the kept checkpoint is
calibrated for the node's count at the end (lpr_core.train.calibrate). OUT/steps.csv logs every training step's
wall and CPU seconds, loss and resident memory.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from lpr_core.config import load_detector_config
from lpr_core.datasets.base import PlaceSequence, open_datasets
from lpr_core.datasets.cache import PreparedCache, default_cache_root
from lpr_core.datasets.mining import PlaceIndex
from lpr_core.errors import ConfigError
from lpr_core.eval.metrics import loop_closure_pr
from lpr_core.files import atomic_write, atomic_write_text
from lpr_core.models import DescriptorModel, load_model
from lpr_core.models.torch_model import AUTO_VIEW_CHOICES, AUTO_VIEWS, TorchDescriptorModel
from lpr_core.preprocess import PreparedScan
from lpr_core.train.augment import augment
from lpr_core.train.config import TrainConfig
from lpr_core.train.losses import compute_loss

LOG_FIELDS = ("epoch", "step", "seconds", "train_loss", "active", "pos_d", "neg_d", "val_recall_at_1", "val_f1_max",
              "val_threshold")
STEP_FIELDS = ("epoch", "step", "wall_s", "cpu_s", "loss", "rss_mib")  # OUT/steps.csv: one row a training step


@dataclass
class TrainResult:
    checkpoint: Path
    epochs_done: int
    steps: int
    wall_s: float
    validation: dict[str, float] = field(default_factory=dict)  # of the checkpoint: the best validated epoch
    best_epoch: int = 0  # 0: no epoch finished yet
    calibrated: dict[int, dict[str, float]] = field(default_factory=dict)  # the node's yaw_views, when validated at others


def build_model(config: TrainConfig, params_file: str | None = None, init: str | None = None) -> TorchDescriptorModel:
    """The network exactly as the node builds it (config/<model>.yaml, or a params file), with the yaw_views it
    validates at (config.validation_yaw_views, or the node's): untrained, or with the weights of the checkpoint
    `init` (fine-tuning), which the node's checks refuse by name when it is of another model, other parameters or
    another preprocessing."""
    views = {"yaw_views": config.validation_yaw_views} if config.validation_yaw_views else {}
    detector = load_detector_config(params_file, config.model,
                                    {"checkpoint": init or "none", "distance_threshold": 1.0, **views})
    model = load_model(detector, warn=lambda text: None)
    if not isinstance(model, TorchDescriptorModel):
        raise ValueError(f"model {config.model} is training-free")
    return model


def describe_sequence(model: DescriptorModel, cache: PreparedCache, sequence: PlaceSequence, batch: int = 16) -> np.ndarray:
    """Descriptors (N x descriptor size, flattened) of every scan of a sequence through the cache: a learned model
    in eval mode through embed_views() (its yaw_views, as at inference), a training-free one through describe()."""
    rows = []
    if not isinstance(model, TorchDescriptorModel):
        for start in range(0, len(sequence), batch):
            prepared = [cache.get(sequence, i) for i in range(start, min(start + batch, len(sequence)))]
            rows.append(model.describe(prepared).reshape(len(prepared), -1))
        return np.concatenate(rows) if rows else np.zeros((0, int(np.prod(model.descriptor_shape))), np.float32)
    was_training = model.network.training
    model.network.eval()
    with torch.inference_mode():
        for start in range(0, len(sequence), batch):
            prepared = [cache.get(sequence, i) for i in range(start, min(start + batch, len(sequence)))]
            rows.append(model.embed_views(prepared).float().cpu().numpy())
    model.network.train(was_training)
    return np.concatenate(rows) if rows else np.zeros((0, model.descriptor_dim), np.float32)


def validate(model: TorchDescriptorModel, cache: PreparedCache, sequences: list[PlaceSequence],
             config: TrainConfig) -> dict[str, float]:
    """Loop-closure figures on the held-out sequences (mean over them): recall@1 of revisits, F1max, threshold; true
    and false loops by config.validation_radii."""
    figures = []
    for seq in sequences:
        d = describe_sequence(model, cache, seq)
        r = loop_closure_pr(d, seq.positions, seq.stamps_ns, config.validation_window_s, *config.validation_radii)
        if r.revisits:
            figures.append((r.recall_at_1, r.f1_max, r.threshold_at_f1_max))
    if not figures:
        return {"val_recall_at_1": float("nan"), "val_f1_max": float("nan"), "val_threshold": float("nan")}
    a = np.array(figures, dtype=np.float64)
    return {"val_recall_at_1": float(a[:, 0].mean()), "val_f1_max": float(a[:, 1].mean()),
            "val_threshold": float(np.nanmean(a[:, 2]))}


def train(config: TrainConfig, out_dir: str | Path, *, params_file: str | None = None, device: str = "cpu",
          command: str = "", progress: bool = True, cache_root: Path | None = None, init: str | None = None
          ) -> TrainResult:
    """Train (or resume) config.model into out_dir, from untrained weights or from the checkpoint `init`
    (fine-tuning: epoch 0 of the log then validates that checkpoint); returns where the checkpoint is and what it
    reached."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(config.num_threads)
    started = time.monotonic()
    source = commit()  # the code this run started from: later commits while it trains are not what it ran
    model = build_model(config, params_file, init)
    initial = {"path": model.weights, "sha256": model.weights_digest()} if init else None  # what load_checkpoint read
    _batchnorm_layers(model, config)  # a misspelt training_batchnorm name fails now, not after preparing the data
    if device != "cpu":
        from lpr_core.models.torch_model import torch_device

        model.torch_device = torch_device(device)
        model.network.to(model.torch_device)
    train_seqs = open_datasets(list(config.data), options=config.source_options())
    val_seqs = open_datasets(list(config.validation), options=config.source_options(validation=True))
    index = PlaceIndex(train_seqs, config.positive_m, config.negative_m, config.max_positive_gap_s, config.min_positive_gap_s)
    cache = PreparedCache(cache_root or default_cache_root(), model)
    _prepare_all(cache, train_seqs + val_seqs, progress, config.num_threads)

    optimiser = torch.optim.AdamW(model.network.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    state_path = out / "state.pt"
    epoch, step, elapsed_before = 0, 0, 0.0
    if state_path.is_file():
        state = torch.load(state_path, map_location=model.torch_device, weights_only=True)
        model.network.load_state_dict(state["network"])
        optimiser.load_state_dict(state["optimiser"])
        epoch, step, elapsed_before = int(state["epoch"]), int(state["step"]), float(state["elapsed_s"])
        print(f"resuming {config.model} from {state_path}: epoch {epoch}, step {step}", file=sys.stderr)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=max(config.epochs, 1), last_epoch=epoch - 1) \
        if epoch else torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=max(config.epochs, 1))
    if not state_path.is_file() and not _logged_epochs(out):
        untrained = validate(model, cache, val_seqs, config)
        _append_log(out / "log.csv", {"epoch": 0, "step": 0, "seconds": 0.0, **untrained})
        print(f"{'initial (' + str(init) + ')' if init else 'untrained'}: validation recall@1 "
              f"{untrained['val_recall_at_1']:.3f}, F1max {untrained['val_f1_max']:.3f}", file=sys.stderr)
    started = time.monotonic()  # the time budget is training and each epoch's validation: preparing samples and
                                # validating the untrained network before them are not in it
    best_epoch, validation = _best_validation(out)
    budget_s = config.time_budget_min * 60
    while epoch < config.epochs:
        if config.patience and epoch - best_epoch >= config.patience:
            print(f"no better validation in the {epoch - best_epoch} epochs since epoch {best_epoch} (patience "
                  f"{config.patience}): stopping", file=sys.stderr)
            break
        rng = np.random.default_rng([config.seed, epoch])
        batches = index.batches(config.batch_size, rng, config.pairs_per_anchor, config.one_sequence_batches)
        if config.steps_per_epoch:
            batches = batches[: config.steps_per_epoch]
        _train_mode(model, config)
        bar = tqdm(batches, desc=f"{config.model} epoch {epoch + 1}/{config.epochs}", file=sys.stderr, disable=not progress,
                   dynamic_ncols=True, unit="step")
        losses: list[float] = []
        stats: dict[str, list[float]] = {"active": [], "pos_d": [], "neg_d": []}
        out_of_time = False
        epoch_started = time.monotonic()
        step_log = _StepLog(out / "steps.csv")
        for batch in bar:
            prepared = _batch_inputs(cache, index, batch, config, rng)
            positive, negative = (torch.from_numpy(m).to(model.torch_device) for m in index.pair_masks(batch))
            loss, info = _step(model, optimiser, prepared, positive, negative, config)
            losses.append(loss)
            step_log.write(epoch + 1, step + 1, loss)
            for k in stats:
                stats[k].append(info[k])
            step += 1
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}", active=f"{info['active']:.2f}")
            if not progress and len(losses) % 25 == 0:  # a log line now and then when there is no progress bar
                rate = (time.monotonic() - epoch_started) / len(losses)  # training steps only, no validation
                print(f"{config.model} epoch {epoch + 1} step {len(losses)}/{len(batches)}: loss "
                      f"{np.mean(losses[-25:]):.4f}, {rate:.1f} s/step", file=sys.stderr, flush=True)
            if elapsed_before + time.monotonic() - started > budget_s:
                out_of_time = True
                break
        bar.close()
        step_log.close()
        if out_of_time:
            print(f"time budget of {config.time_budget_min:g} min reached in epoch {epoch + 1} (state.pt: epoch {epoch}); "
                  f"the checkpoint is the best validated, epoch {best_epoch}", file=sys.stderr)
            break
        scheduler.step()
        epoch += 1
        validation_started = time.monotonic()
        _estimate_batchnorm(model, cache, index, config, np.random.default_rng([config.seed, epoch, 1]))
        figures = validate(model, cache, val_seqs, config)
        elapsed = elapsed_before + time.monotonic() - started
        validation_s = time.monotonic() - validation_started
        row = {"epoch": epoch, "step": step, "seconds": round(elapsed, 1),
               "train_loss": float(np.mean(losses)) if losses else float("nan"),
               **{k: _finite_mean(v) for k, v in stats.items()}, **figures}
        _append_log(out / "log.csv", row)
        if best_epoch == 0 or _score(figures) > _score(validation):
            best_epoch, validation = epoch, figures
            _save_checkpoint(model, out, config, command, source, epoch, step, elapsed, validation,
                             _untrained_validation(out), initial)
        with atomic_write(state_path) as f:
            torch.save({"network": model.network.state_dict(), "optimiser": optimiser.state_dict(), "epoch": epoch, "step": step,
                        "elapsed_s": elapsed}, f)
        _plot(out / "log.csv", out / "curves.png")
        print(f"epoch {epoch}: loss {row['train_loss']:.4f}, validation recall@1 {figures['val_recall_at_1']:.3f}, "
              f"F1max {figures['val_f1_max']:.3f} (best: epoch {best_epoch}; {validation_started - epoch_started:.0f} s "
              f"training, {validation_s:.0f} s validation)", file=sys.stderr)
    wall_s = elapsed_before + time.monotonic() - started
    start_figures = _untrained_validation(out)
    if init and best_epoch and start_figures and _score(validation) <= _score(start_figures):
        print(f"no epoch validated above the initial checkpoint {init} (recall@1 + F1max "
              f"{_score(start_figures):.3f}; the kept epoch {best_epoch}: {_score(validation):.3f}): keep using it",
              file=sys.stderr)
    calibrated = _calibrate_for_node(config, out, params_file, command, cache_root) if best_epoch else {}
    return TrainResult(out / f"{config.model}.pt", epoch, step, wall_s, validation, best_epoch, calibrated)


def _calibrate_for_node(config: TrainConfig, out: Path, params_file: str | None, command: str,
                        cache_root: Path | None) -> dict[int, dict[str, float]]:
    """The kept checkpoint's threshold for each yaw_views the node may run with (its count; 1 and 2 for yaw_views 0)
    that its sidecar lacks (validated at another count), as `lpr calibrate` records it. Not in the time budget."""
    checkpoint = out / f"{config.model}.pt"
    if not checkpoint.is_file():
        return {}
    detector = load_detector_config(params_file, config.model, {"checkpoint": str(checkpoint), "distance_threshold": 1.0})
    node_model = load_model(detector, warn=lambda text: None)  # refuses a missing or corrupt sidecar by name
    if not isinstance(node_model, TorchDescriptorModel):
        return {}
    counts = AUTO_VIEW_CHOICES if detector.yaw_views == AUTO_VIEWS else (detector.yaw_views,)
    missing = []
    for views in counts:  # the validated count has the training's threshold; a resumed run may have the others
        node_model.set_yaw_views(views)
        if node_model.calibrated_threshold is None:
            missing.append(views)
    if not missing:
        return {}
    from lpr_core.train.calibrate import calibrate  # it validates with this module's validate()

    print(f"calibrating {checkpoint} for the node's yaw_views {', '.join(map(str, missing))}", file=sys.stderr)
    return calibrate(config, str(checkpoint), missing, params_file=params_file,
                     command=f"{command} (after training: validated at yaw_views {config.validation_yaw_views or 'of the node'})",
                     cache_root=cache_root)


class _StepLog:
    """Appends one row a training step to OUT/steps.csv: its wall and process CPU seconds (all threads: CPU well
    below threads x wall means the cores were taken by something else), the loss and the resident memory."""

    def __init__(self, path: Path) -> None:
        new = not path.is_file()
        self._file = path.open("a", encoding="utf-8")
        if new:
            self._file.write(",".join(STEP_FIELDS) + "\n")
        self._wall, self._cpu = time.monotonic(), time.process_time()

    def write(self, epoch: int, step: int, loss: float) -> None:
        wall, cpu = time.monotonic(), time.process_time()
        self._file.write(f"{epoch},{step},{wall - self._wall:.3f},{cpu - self._cpu:.3f},{loss:.6g},{_rss_mib():.0f}\n")
        self._file.flush()
        self._wall, self._cpu = wall, cpu

    def close(self) -> None:
        self._file.close()


def _rss_mib() -> float:
    """This process's resident memory now (Linux /proc; NaN elsewhere)."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, ValueError, IndexError):
        return float("nan")
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def _prepare_all(cache: PreparedCache, sequences: list[PlaceSequence], progress: bool, workers: int) -> None:
    """Fill the cache once (the simulator renders, the preprocessing runs) before the first epoch, in `workers`
    processes (the run's --threads: the cores it was given)."""
    total = sum(len(s) for s in sequences)
    started = time.monotonic()
    with tqdm(total=total, desc="preparing samples", file=sys.stderr, disable=not progress, dynamic_ncols=True,
              unit="scan") as bar:
        prepared = cache.fill(sequences, workers, bar.update)
    if not progress:
        print(f"prepared {prepared} of {total} samples ({total - prepared} cached) in {time.monotonic() - started:.0f} s, "
              f"{workers} process{'es' if workers > 1 else ''}", file=sys.stderr, flush=True)


def _batch_inputs(cache: PreparedCache, index: PlaceIndex, batch: Sequence[int], config: TrainConfig,
                  rng: np.random.Generator) -> list[PreparedScan]:
    """The batch's prepared samples, augmented as training takes them."""
    return [augment(cache.get(index.sequences[s.sequence], s.index), config.augment, rng)
            for s in (index.samples[i] for i in batch)]


def embed_for_training(model: TorchDescriptorModel, prepared: Sequence[PreparedScan], views: int) -> torch.Tensor:
    """B x D training embeddings (with grad), as the node describes with yaw_views `views` (1: the network's own)."""
    with model.trying_yaw_views(views):
        return model.embed_views(prepared)


def _step(model: TorchDescriptorModel, optimiser: torch.optim.Optimizer, prepared: list, positive: torch.Tensor,
          negative: torch.Tensor, config: TrainConfig) -> tuple[float, dict[str, float]]:
    """One optimiser step; with multistage_chunk, the MinkLoc3Dv2 way (embed without grad, loss gradient w.r.t.
    the embeddings, then recompute chunk by chunk with grad and backpropagate that gradient)."""
    optimiser.zero_grad(set_to_none=True)
    if config.multistage_chunk <= 0:
        embeddings = embed_for_training(model, prepared, config.train_yaw_views)
        loss, info = compute_loss(embeddings, positive, negative, config.loss)
        loss.backward()
    else:
        with torch.no_grad():
            embeddings = torch.cat([embed_for_training(model, prepared[i:i + config.multistage_chunk],
                                                       config.train_yaw_views)
                                    for i in range(0, len(prepared), config.multistage_chunk)])
        embeddings.requires_grad_(True)
        loss, info = compute_loss(embeddings, positive, negative, config.loss)
        loss.backward()
        grad = embeddings.grad
        for i in range(0, len(prepared), config.multistage_chunk):
            chunk = embed_for_training(model, prepared[i:i + config.multistage_chunk], config.train_yaw_views)
            chunk.backward(grad[i:i + config.multistage_chunk])
    torch.nn.utils.clip_grad_norm_(model.network.parameters(), 10.0)
    optimiser.step()
    return float(loss.detach()), info


def _save_checkpoint(model: TorchDescriptorModel, out: Path, config: TrainConfig, command: str, source_commit: str,
                     epoch: int, step: int, elapsed_s: float, validation: dict[str, float], untrained: dict[str, float],
                     initial: dict[str, str] | None = None) -> None:
    """The checkpoint and its sidecar; `untrained` holds epoch 0's figures: the untrained network's, or with
    `initial` (the path and sha256 of the checkpoint a fine-tuning started from) that checkpoint's."""
    info: dict[str, Any] = {
        "training": {"command": command, "commit": source_commit, "data": list(config.data),
                     "validation_data": list(config.validation), "epochs": epoch, "steps": step, "seed": config.seed,
                     "wall_time_s": round(elapsed_s, 1),
                     "config": _jsonable(asdict(config)),
                     **({"init_checkpoint": initial} if initial else {})},
        "metrics": validation,
        "untrained_metrics": untrained,
    }
    threshold = validation.get("val_threshold", float("nan"))
    if np.isfinite(threshold) and threshold > 0:
        info["distance_threshold"] = threshold
    model.network.eval()
    model.save_checkpoint(out / f"{config.model}.pt", info)
    _train_mode(model, config)


def _batchnorm_layers(model: TorchDescriptorModel, config: TrainConfig) -> dict[str, torch.nn.Module]:
    """The network's BatchNorm layers by name; a ConfigError, naming them, for a config.training_batchnorm name
    that is not one."""
    norms = {name: m for name, m in model.network.named_modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)}
    unknown = [name for name in config.training_batchnorm if name not in norms]
    if unknown:
        raise ConfigError(f"training_batchnorm names {', '.join(unknown)}, which are not BatchNorm layers of "
                          f"{config.model} (its last ones: {', '.join(list(norms)[-4:])})")
    return norms


def _train_mode(model: TorchDescriptorModel, config: TrainConfig) -> None:
    """The network in training mode; with freeze_batchnorm, its BatchNorm layers stay in eval mode, except those
    config.training_batchnorm names."""
    model.network.train()
    trained = _batch_statistics_layers(model, config)
    for module in _batchnorm_layers(model, config).values():
        if module not in trained:
            module.eval()


def _batch_statistics_layers(model: TorchDescriptorModel, config: TrainConfig) -> list[torch.nn.Module]:
    """The BatchNorm layers that train on batch statistics: all, or with freeze_batchnorm those training_batchnorm
    names."""
    return [m for name, m in _batchnorm_layers(model, config).items()
            if not config.freeze_batchnorm or name in config.training_batchnorm]


def _estimate_batchnorm(model: TorchDescriptorModel, cache: PreparedCache, index: PlaceIndex, config: TrainConfig,
                        rng: np.random.Generator) -> None:
    """With config.batchnorm_estimate_batches, the statistics of the BatchNorm layers that train on batch statistics
    (all of them, or with freeze_batchnorm those training_batchnorm names) replaced by their average over that many
    augmented training batches under the current weights (precise BN), so that validation and the saved checkpoint
    run the network that was trained."""
    layers = _batch_statistics_layers(model, config)
    if config.batchnorm_estimate_batches <= 0 or not layers:
        return
    momenta = [m.momentum for m in layers]
    model.network.eval()
    for m in layers:
        m.reset_running_stats()
        m.momentum = None  # a cumulative average over the batches below
        m.train()
    batches = index.batches(config.batch_size, rng, config.pairs_per_anchor, config.one_sequence_batches)
    with torch.no_grad():
        for batch in batches[: config.batchnorm_estimate_batches]:
            embed_for_training(model, _batch_inputs(cache, index, batch, config, rng), config.train_yaw_views)
    for m, momentum in zip(layers, momenta, strict=True):
        m.momentum = momentum
    model.network.eval()


def _finite_mean(values: list[float]) -> float:
    finite = [v for v in values if np.isfinite(v)]
    return float(np.mean(finite)) if finite else float("nan")


def commit() -> str:
    """The git commit of this checkout ("" when it is not one, e.g. an installed package)."""
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10,
                              cwd=Path(__file__).resolve().parents[2]).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value, default=list))


def _append_log(path: Path, row: dict[str, float]) -> None:
    rows = list(csv.DictReader(path.open())) if path.is_file() else []
    rows = [r for r in rows if int(r["epoch"]) < row["epoch"]] + [{k: row.get(k, "") for k in LOG_FIELDS}]
    text = ",".join(LOG_FIELDS) + "\n" + "".join(",".join(str(r[k]) for k in LOG_FIELDS) + "\n" for r in rows)
    atomic_write_text(path, text)


VALIDATION_FIELDS = ("val_recall_at_1", "val_f1_max", "val_threshold")


def _score(figures: dict[str, float]) -> float:
    """What picks the checkpoint among epochs: validation recall@1 + F1max (NaN: never best)."""
    value = figures.get("val_recall_at_1", float("nan")) + figures.get("val_f1_max", float("nan"))
    return value if np.isfinite(value) else -np.inf


def _logged_epochs(out: Path) -> dict[int, dict[str, float]]:
    path = out / "log.csv"
    if not path.is_file():
        return {}
    return {int(r["epoch"]): {k: float(r[k]) if r.get(k) not in (None, "") else float("nan") for k in VALIDATION_FIELDS}
            for r in csv.DictReader(path.open())}


def _untrained_validation(out: Path) -> dict[str, float]:
    return _logged_epochs(out).get(0, {})


def _best_validation(out: Path) -> tuple[int, dict[str, float]]:
    """The best trained epoch of the log so far (a resumed run keeps its checkpoint unless it does better)."""
    trained = {e: v for e, v in _logged_epochs(out).items() if e > 0}
    if not trained:
        return 0, {}
    best = max(trained, key=lambda e: (_score(trained[e]), -e))
    return best, trained[best]


def _plot(log: Path, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(log.open()))
    epochs = [int(r["epoch"]) for r in rows]
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4), dpi=100)
    value = lambda r, k: float(r[k]) if r.get(k) else float("nan")  # noqa: E731  (epoch 0, untrained, has no loss)
    left.plot(epochs, [value(r, "train_loss") for r in rows], "o-")
    left.set_xlabel("epoch")
    left.set_ylabel("training loss")
    for key in ("val_recall_at_1", "val_f1_max"):
        right.plot(epochs, [value(r, key) for r in rows], "o-", label=key)
    right.set_xlabel("epoch")
    right.set_ylim(0, 1)
    right.legend()
    fig.tight_layout()
    with atomic_write(png) as f:
        fig.savefig(f, format="png")
    plt.close(fig)
