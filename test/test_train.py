"""`lpr train` end to end on tiny simulated data: the untrained network is validated first, the checkpoint is the
best validated epoch (not the last), its sidecar carries what the issue asks for, the node's model loads it, and
a second run of the same command resumes instead of starting over. A few steps, not a real training."""

from __future__ import annotations

import csv
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import yaml

from lpr_core.config import load_detector_config
from lpr_core.models import load_model
from lpr_core.scan import Scan
from lpr_ros.cli import main

TINY = {
    "model": "gcp_net",
    "data": ["sim:5:vlp16"],
    "validation": ["sim:0:vlp16:loop"],  # a loop that closes within its 60 scans: validation has revisits
    "sim": {"scans": 24, "camera": False, "randomize": True},
    "validation_sim": {"scans": 60, "spacing": 3.0},
    "validation_window_s": 1.0,
    "positive_m": 4.0,
    "negative_m": 20.0,
    "batch_size": 4,
    "epochs": 2,
    "steps_per_epoch": 2,
    "loss": {"name": "lazy_quadruplet", "margin": 0.5, "second_margin": 0.2},
}


def _log(out: Path) -> list[dict[str, str]]:
    return list(csv.DictReader((out / "log.csv").open()))


def _score(row: dict[str, str]) -> float:
    return float(row["val_recall_at_1"]) + float(row["val_f1_max"])


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")  # the prepared-sample cache of these tests only


@pytest.fixture()
def tiny_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, cache_dir: Path) -> Path:
    monkeypatch.setenv("LPR_CACHE_DIR", str(cache_dir))
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(TINY))
    return path


def test_train_validates_the_untrained_net_keeps_the_best_epoch_and_resumes(tiny_config: Path, tmp_path: Path,
                                                                            capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "run"
    argv = ["train", "--model", "gcp_net", "--config", str(tiny_config), "--out", str(out), "--no-progress", "--threads", "1"]
    assert main(argv) == 0
    rows = _log(out)
    assert [int(r["epoch"]) for r in rows] == [0, 1, 2]
    assert rows[0]["step"] == "0" and rows[0]["train_loss"] == ""  # epoch 0: the untrained network, before any step
    assert all(np.isfinite(_score(r)) for r in rows)  # the validation loop has revisits to score
    best = max((1, 2), key=lambda e: (_score(rows[e]), -e))

    sidecar = json.loads((out / "gcp_net.pt.json").read_text())
    assert sidecar["training"]["epochs"] == best and sidecar["training"]["steps"] == 2 * best
    assert sidecar["metrics"]["val_f1_max"] == pytest.approx(float(rows[best]["val_f1_max"]))
    assert sidecar["untrained_metrics"]["val_recall_at_1"] == pytest.approx(float(rows[0]["val_recall_at_1"]))
    assert sidecar["training"]["command"].startswith("lpr train --model gcp_net --config ")
    assert sidecar["training"]["data"] == ["sim:5:vlp16"] and sidecar["training"]["seed"] == 0
    assert sidecar["training"]["wall_time_s"] > 0
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                          cwd=Path(__file__).resolve().parents[1]).stdout.strip()
    assert sidecar["training"]["commit"] == head  # the commit the run started from (this checkout's)
    if np.isfinite(sidecar["metrics"]["val_threshold"]) and sidecar["metrics"]["val_threshold"] > 0:
        assert sidecar["distance_threshold"] == pytest.approx(sidecar["metrics"]["val_threshold"])
    assert f"(epoch {best}, the best validated" in capsys.readouterr().out
    assert (out / "curves.png").stat().st_size > 1000

    # the node's model takes the checkpoint: its calibrated threshold, its weights, descriptors of a real shape
    detector = load_detector_config(None, "gcp_net", {"checkpoint": str(out / "gcp_net.pt")})
    model = load_model(detector, warn=lambda text: None)
    rng = np.random.default_rng(0)
    points = rng.uniform(-30, 30, (5000, 3)).astype(np.float32)
    points[:, 2] = rng.uniform(-1.5, 3.0, 5000)
    descriptor = model.describe([model.prepare(Scan(points=points, stamp_ns=0))])
    assert descriptor.shape[0] == 1 and np.isfinite(descriptor).all()
    if "distance_threshold" in sidecar:
        assert model.calibrated_threshold == pytest.approx(sidecar["distance_threshold"])

    # the same command with one more epoch resumes from state.pt: epochs 1-2 are not redone
    assert main([*argv, "--epochs", "3"]) == 0
    rows = _log(out)
    assert [int(r["epoch"]) for r in rows] == [0, 1, 2, 3] and rows[3]["step"] == "6"
    assert "resuming gcp_net" in capsys.readouterr().err
    sidecar = json.loads((out / "gcp_net.pt.json").read_text())
    best = max((1, 2, 3), key=lambda e: (_score(rows[e]), -e))
    assert sidecar["training"]["epochs"] == best


def test_train_stops_when_validation_has_not_improved_for_patience_epochs(tiny_config: Path, tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture) -> None:
    # lr 0 and frozen BatchNorm: the weights never change, so no epoch after the first validates better
    frozen = {**TINY, "lr": 0.0, "freeze_batchnorm": True, "epochs": 6, "steps_per_epoch": 1, "patience": 2}
    tiny_config.write_text(yaml.safe_dump(frozen))
    out = tmp_path / "run"
    assert main(["train", "--model", "gcp_net", "--config", str(tiny_config), "--out", str(out), "--no-progress",
                 "--threads", "1"]) == 0
    rows = _log(out)
    assert [int(r["epoch"]) for r in rows] == [0, 1, 2, 3]  # epochs 2 and 3 did not beat epoch 1: no epoch 4
    assert len({_score(r) for r in rows}) == 1  # the untrained network's figures, every time
    assert "(patience 2): stopping" in capsys.readouterr().err
    assert json.loads((out / "gcp_net.pt.json").read_text())["training"]["epochs"] == 1


def test_frozen_batchnorm_keeps_its_statistics_except_in_the_layers_named_to_train(
        tiny_config: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    import torch

    # lr 0: only the BatchNorm statistics can change, and only in the layer left to train on batch statistics
    named = {**TINY, "lr": 0.0, "freeze_batchnorm": True, "training_batchnorm": ["vlad.bn2"], "epochs": 1}
    tiny_config.write_text(yaml.safe_dump(named))
    out = tmp_path / "run"
    assert main(["train", "--model", "gcp_net", "--config", str(tiny_config), "--out", str(out), "--no-progress",
                 "--threads", "1"]) == 0
    state = torch.load(out / "gcp_net.pt")
    initial = load_model(load_detector_config(None, "gcp_net", {"checkpoint": "none", "distance_threshold": 1.0}),
                         warn=lambda t: None).network.state_dict()
    moved = {key.rsplit(".", 1)[0] for key in state if key.endswith("running_mean")
             and not torch.equal(state[key], initial[key])}
    assert moved == {"vlad.bn2"}
    tiny_config.write_text(yaml.safe_dump({**named, "training_batchnorm": ["vlad.nosuch"]}))
    capsys.readouterr()
    assert main(["train", "--model", "gcp_net", "--config", str(tiny_config), "--out", str(tmp_path / "bad"),
                 "--no-progress", "--threads", "1"]) == 2
    assert "training_batchnorm names vlad.nosuch, which are not BatchNorm layers of gcp_net" in capsys.readouterr().err
    assert not (tmp_path / "bad" / "log.csv").exists()  # refused before preparing data and validating anything


def test_batchnorm_statistics_estimated_before_validation_are_those_of_the_trained_network(
        tiny_config: Path, tmp_path: Path) -> None:
    """MPOE-Net's FC outputs vary by ~1e-10: the running variance of the BatchNorm after them, trained on batch
    statistics, starts at 1 and keeps 0.9^steps of it, so eval mode squashes the descriptors; estimated on training
    batches before validation (batchnorm_estimate_batches), it is the variance the layer sees."""
    import torch

    from lpr_core.datasets.base import open_dataset
    from lpr_core.train.trainer import embed_for_training

    named = {**TINY, "model": "mpoe_net", "lr": 0.0, "freeze_batchnorm": True, "training_batchnorm": ["bn"], "epochs": 1}
    tiny_config.write_text(yaml.safe_dump({**named, "batchnorm_estimate_batches": 3}))
    out = tmp_path / "run"
    assert main(["train", "--model", "mpoe_net", "--config", str(tiny_config), "--out", str(out), "--no-progress",
                 "--threads", "1"]) == 0
    estimated = torch.load(out / "mpoe_net.pt")["bn.running_var"]
    model = load_model(load_detector_config(None, "mpoe_net", {"checkpoint": "none", "distance_threshold": 1.0}),
                       warn=lambda t: None)
    drive = open_dataset("sim:5:vlp16", options={"sim": TINY["sim"]})[0]
    seen: list[torch.Tensor] = []
    model.network.bn.register_forward_hook(lambda module, inputs, output: seen.append(inputs[0].detach()))
    model.network.eval()
    with torch.no_grad():
        embed_for_training(model, [model.prepare(drive.scan(i)) for i in range(0, 24, 3)], 1)
    actual = seen[0].var(dim=0)
    assert float(actual.mean()) < 1e-6  # the collapse the option is for: without the estimate, two training steps
    # leave the running variance at 0.9^2 of its initial 1, a million times what the layer sees
    ratio = float((estimated / actual).median())
    assert 0.1 < ratio < 10, ratio  # estimated on other (augmented) scans of the drive: the same order


def test_init_fine_tunes_from_a_checkpoint_validated_first_and_refuses_one_of_another_model(
        tiny_config: Path, tmp_path: Path, cache_dir: Path, capsys: pytest.CaptureFixture) -> None:
    """--init: training starts from a checkpoint's weights (fine-tuning) instead of untrained ones; epoch 0 of the
    log validates that checkpoint and the sidecar names it; a checkpoint of another model is refused by name before
    any data is prepared."""
    import torch

    from lpr_core.datasets.base import open_datasets
    from lpr_core.datasets.cache import PreparedCache
    from lpr_core.models.torch_model import file_digest
    from lpr_core.resources import shipped_checkpoint
    from lpr_core.train.config import load_train_config
    from lpr_core.train.trainer import build_model, validate

    named = {**TINY, "epochs": 1, "lr": 0.0, "freeze_batchnorm": True}  # nothing may move the weights
    tiny_config.write_text(yaml.safe_dump(named))
    config = load_train_config("gcp_net", tiny_config)
    start = build_model(config)
    torch.manual_seed(1)
    with torch.no_grad():
        for p in start.network.parameters():
            p.add_(0.05 * torch.randn_like(p))  # other weights than the untrained ones
    init = tmp_path / "start.pt"
    start.save_checkpoint(init)
    out = tmp_path / "run"
    assert main(["train", "--model", "gcp_net", "--config", str(tiny_config), "--init", str(init), "--out", str(out),
                 "--no-progress", "--threads", "1"]) == 0
    assert f"initial ({init})" in capsys.readouterr().err
    trained, started = torch.load(out / "gcp_net.pt"), torch.load(init)
    untrained = build_model(config).network.state_dict()
    assert all(torch.equal(trained[k], started[k]) for k in started)  # lr 0 from the checkpoint: its weights
    assert not all(torch.equal(trained[k], untrained[k]) for k in untrained)
    sidecar = json.loads((out / "gcp_net.pt.json").read_text())
    assert sidecar["training"]["init_checkpoint"] == {"path": str(init), "sha256": file_digest(init)}
    initial = build_model(config, init=str(init))
    val_seqs = open_datasets(list(config.validation), options=config.source_options(validation=True))
    figures = validate(initial, PreparedCache(cache_dir, initial), val_seqs, config)
    first = _log(out)[0]
    assert float(first["val_recall_at_1"]) == pytest.approx(figures["val_recall_at_1"])
    assert float(first["val_f1_max"]) == pytest.approx(figures["val_f1_max"])
    assert sidecar["untrained_metrics"]["val_f1_max"] == pytest.approx(figures["val_f1_max"])  # epoch 0: the start

    other = shipped_checkpoint("fgf_net")
    if other is None:
        pytest.skip("no shipped fgf_net checkpoint to refuse")
    assert main(["train", "--model", "gcp_net", "--config", str(tiny_config), "--init", str(other),
                 "--out", str(tmp_path / "bad"), "--no-progress", "--threads", "1"]) == 2
    assert f"checkpoint {other} was trained for model" in capsys.readouterr().err
    assert not (tmp_path / "bad" / "log.csv").exists()


def test_validation_scores_loops_at_its_own_radii_when_set(tiny_config: Path, cache_dir: Path) -> None:
    """validation_tp_m / validation_fp_m: validation scores top-1 loop closure at those distances (lpr eval's
    3 m / 20 m, say), not at the mining's positive_m / negative_m, exactly as loop_closure_pr does there."""
    from lpr_core.datasets.base import open_datasets
    from lpr_core.datasets.cache import PreparedCache
    from lpr_core.errors import ConfigError
    from lpr_core.eval.metrics import loop_closure_pr
    from lpr_core.train.config import load_train_config
    from lpr_core.train.trainer import build_model, describe_sequence, validate

    mined = load_train_config("gcp_net", tiny_config)  # positive_m 4, negative_m 20: validation at those
    tight = load_train_config("gcp_net", tiny_config, {"validation_tp_m": 2.5, "validation_fp_m": 8.0})
    model = build_model(mined)
    sequences = open_datasets(list(mined.validation), options=mined.source_options(validation=True))
    cache = PreparedCache(cache_dir, model)
    d = describe_sequence(model, cache, sequences[0])
    revisits = []
    for config, (tp, fp) in ((mined, (4.0, 20.0)), (tight, (2.5, 8.0))):
        r = loop_closure_pr(d, sequences[0].positions, sequences[0].stamps_ns, config.validation_window_s, tp, fp)
        figures = validate(model, cache, sequences, config)
        assert figures["val_recall_at_1"] == pytest.approx(r.recall_at_1)
        assert figures["val_f1_max"] == pytest.approx(r.f1_max)
        revisits.append(r.revisits)
    assert revisits[0] > revisits[1] > 0  # the radius decides which scans count as revisits
    with pytest.raises(ConfigError, match="validation_tp_m < validation_fp_m"):
        load_train_config("gcp_net", tiny_config, {"validation_tp_m": 30.0})


def test_train_validating_at_one_view_calibrates_the_kept_checkpoint_for_the_nodes_views_and_logs_each_step(
        tiny_config: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from lpr_core.detector import distance_threshold

    tiny_config.write_text(yaml.safe_dump({**TINY, "validation_yaw_views": 1}))  # gcp_net's node may choose 2 views
    out = tmp_path / "run"
    assert main(["train", "--model", "gcp_net", "--config", str(tiny_config), "--out", str(out), "--no-progress",
                 "--threads", "1"]) == 0
    assert "calibrated for the node's yaw_views 2: distance_threshold" in capsys.readouterr().out
    sidecar = json.loads((out / "gcp_net.pt.json").read_text())
    assert sidecar["yaw_views"] == 1  # the training's validation, and so its distance_threshold, was at one view
    assert set(sidecar["distance_thresholds"]) == {"2"} and sidecar["distance_thresholds"]["2"] > 0
    assert "(after training: validated at yaw_views 1)" in sidecar["calibration"]["2"]["command"]
    rows = _log(out)
    best = int(sidecar["training"]["epochs"])
    assert sidecar["metrics"]["val_f1_max"] == pytest.approx(float(rows[best]["val_f1_max"]))
    config = load_detector_config(None, "gcp_net", {"checkpoint": str(out / "gcp_net.pt")})
    assert config.yaw_views == 0  # the node's default: 1 or 2 by the field of view, each at its own threshold
    for views, threshold in ((1, sidecar["distance_threshold"]), (2, sidecar["distance_thresholds"]["2"])):
        fixed = load_detector_config(None, "gcp_net", {"checkpoint": str(out / "gcp_net.pt"), "yaw_views": views})
        assert distance_threshold(fixed, load_model(fixed, warn=lambda t: None)) == threshold

    steps = list(csv.DictReader((out / "steps.csv").open()))
    assert [(int(r["epoch"]), int(r["step"])) for r in steps] == [(1, 1), (1, 2), (2, 3), (2, 4)]
    assert all(float(r["wall_s"]) > 0 and float(r["cpu_s"]) > 0 and float(r["rss_mib"]) > 100 for r in steps)
    assert all(np.isfinite(float(r["loss"])) for r in steps)

    # a resumed run appends its steps, and does not calibrate again a checkpoint that already has the threshold
    assert main(["train", "--model", "gcp_net", "--config", str(tiny_config), "--out", str(out), "--no-progress",
                 "--threads", "1", "--epochs", "3"]) == 0
    steps = list(csv.DictReader((out / "steps.csv").open()))
    assert [int(r["step"]) for r in steps] == [1, 2, 3, 4, 5, 6]
    after = json.loads((out / "gcp_net.pt.json").read_text())
    if after["training"]["epochs"] == best:  # epoch 3 did not beat the kept one: nothing to calibrate
        assert after["calibration"] == sidecar["calibration"]
    # a new best is a new sidecar, written without distance_thresholds: the node's one is there only if calibrated afresh
    assert set(after["distance_thresholds"]) == {"2"}


def test_lpr_calibrate_records_a_threshold_per_yaw_views_that_the_node_takes(tiny_config: Path, tmp_path: Path,
                                                                             capsys: pytest.CaptureFixture) -> None:
    from lpr_core.detector import distance_threshold
    from lpr_core.errors import ConfigError

    one_epoch = {**TINY, "epochs": 1, "steps_per_epoch": 1}
    tiny_config.write_text(yaml.safe_dump(one_epoch))
    out = tmp_path / "run"
    assert main(["train", "--model", "gcp_net", "--config", str(tiny_config), "--out", str(out), "--no-progress",
                 "--threads", "1"]) == 0
    checkpoint = out / "gcp_net.pt"
    before = json.loads(Path(f"{checkpoint}.json").read_text())
    # validated at the node's yaw_views 0, which chose 2 on the simulated sweeps: lpr train added the other count
    assert before["yaw_views"] == 2 and set(before["distance_thresholds"]) == {"1"}
    weights = checkpoint.read_bytes()
    capsys.readouterr()
    assert main(["calibrate", "--model", "gcp_net", "--checkpoint", str(checkpoint), "--config", str(tiny_config),
                 "--yaw-views", "1", "4", "--threads", "1"]) == 0
    assert "gcp_net yaw_views 4: distance_threshold" in capsys.readouterr().out
    after = json.loads(Path(f"{checkpoint}.json").read_text())
    assert checkpoint.read_bytes() == weights  # the weights are not touched: databases built with them stay valid
    calibrations = ("distance_thresholds", "calibration")
    assert {k: v for k, v in after.items() if k not in calibrations} == {k: v for k, v in before.items() if k not in calibrations}
    assert set(after["distance_thresholds"]) == {"1", "4"} and all(t > 0 for t in after["distance_thresholds"].values())
    assert after["calibration"]["4"]["command"].startswith("lpr calibrate --model gcp_net ")
    assert after["calibration"]["4"]["metrics"]["val_threshold"] == after["distance_thresholds"]["4"]
    # the node's threshold is the one calibrated for the yaw_views it runs with; none for an uncalibrated count
    for views in (1, 4):
        config = load_detector_config(None, "gcp_net", {"checkpoint": str(checkpoint), "yaw_views": views})
        assert distance_threshold(config, load_model(config, warn=lambda t: None)) == after["distance_thresholds"][str(views)]
    config = load_detector_config(None, "gcp_net", {"checkpoint": str(checkpoint), "yaw_views": 3})
    with pytest.raises(ConfigError, match="no calibrated distance_threshold"):
        distance_threshold(config, load_model(config, warn=lambda t: None))
    # a corrupt sidecar is refused by name and left as it was
    Path(f"{checkpoint}.json").write_text("{not json")
    assert main(["calibrate", "--model", "gcp_net", "--checkpoint", str(checkpoint), "--config", str(tiny_config),
                 "--threads", "1"]) != 0
    assert "gcp_net.pt.json is unreadable" in capsys.readouterr().err
    assert Path(f"{checkpoint}.json").read_text() == "{not json"


def test_training_at_two_views_embeds_a_scan_turned_180_degrees_as_the_scan_and_trains(
        tiny_config: Path, tmp_path: Path) -> None:
    import torch

    from lpr_core.preprocess import turned_about_sensor
    from lpr_core.sim import SimConfig, simulate_drive
    from lpr_core.train.trainer import embed_for_training

    # fgf_net: a small network whose turned copy embeds well apart at one view (untrained gcp_net's barely does)
    model = load_model(load_detector_config(None, "fgf_net", {"checkpoint": "none", "distance_threshold": 1.0}),
                       warn=lambda t: None)
    model.network.eval()
    scan = simulate_drive(SimConfig(seed=5, scans=2, sensor="vlp16")).frame(0).scan
    prepared = model.prepare(scan)
    turned = turned_about_sensor(prepared, np.pi)
    with torch.no_grad():
        one = embed_for_training(model, [prepared, turned], 1)
        two = embed_for_training(model, [prepared, turned], 2)
    assert torch.linalg.norm(one[0] - one[1]) > 1e-3  # the network alone tells the turned copy apart
    assert torch.linalg.norm(two[0] - two[1]) < 1e-4 * torch.linalg.norm(two[0])  # the node's two-view sum does not
    assert model.yaw_views == load_detector_config(None, "fgf_net", {}).yaw_views  # the model's own count is back

    tiny_config.write_text(yaml.safe_dump({**TINY, "train_yaw_views": 2, "epochs": 1}))
    out = tmp_path / "run"
    assert main(["train", "--model", "gcp_net", "--config", str(tiny_config), "--out", str(out), "--no-progress",
                 "--threads", "1"]) == 0
    sidecar = json.loads((out / "gcp_net.pt.json").read_text())
    assert sidecar["training"]["config"]["train_yaw_views"] == 2
    assert all(np.isfinite(float(r["loss"])) for r in csv.DictReader((out / "steps.csv").open()))
    tiny_config.write_text(yaml.safe_dump({**TINY, "train_yaw_views": 0}))
    assert main(["train", "--model", "gcp_net", "--config", str(tiny_config), "--out", str(tmp_path / "bad"),
                 "--no-progress", "--threads", "1"]) == 2
