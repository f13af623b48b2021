"""`lpr eval` on real KITTI frames, a short simulated loop and a PointNetVLAD fixture: the table and plots are
written, Scan Context finds consecutive frames with its own distance, the histogram baseline works, MapClosures
runs on a simulated sequence and is skipped, with its reason, where scans are not consecutive."""

from __future__ import annotations

import argparse
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from lpr_core.datasets.base import PlaceSequence, open_dataset
from lpr_core.datasets.cache import PreparedCache
from lpr_core.errors import ConfigError
from lpr_core.eval.baselines import NO_MATCH_DISTANCE, map_closures_sequence
from lpr_core.eval.report import write_report
from lpr_core.eval.runner import (
    MAP_CLOSURES,
    REFERENCE,
    EvalConfig,
    Figures,
    build_methods,
    describe,
    distance_matrix,
    evaluate,
    loop_closure,
)
from lpr_core.scan import Scan
from lpr_ros.commands import eval as eval_command

HISTOGRAM = f"histogram ({REFERENCE} input)"


def test_kitti_frames_scan_context_and_histogram_find_consecutive_frames(real_data: Path, tmp_path: Path) -> None:
    spec = str(real_data / "kitti_odometry" / "sequences")
    config = EvalConfig(data=(spec,), retrieval_m=10.0, timing_scans=2)
    results = evaluate(config, progress=False, cache_root=tmp_path / "cache")
    label = results.datasets[0].label
    assert results.datasets[0].retrieval_mode == "leave-one-out"  # five sequences, five groups
    sc = results.figure(REFERENCE, label)
    assert sc.ar1 == 1.0 and sc.recall_at_n[0] == 1.0  # every frame's nearest is a frame of its own place
    assert sc.f1_max is None  # no revisit older than 30 s among these frames
    assert sc.ms_per_scan is not None and sc.ms_per_scan > 0
    histogram = results.figure(HISTOGRAM, label)
    assert histogram.ar1 is not None and histogram.ar1 >= 0.9
    mc = results.figure(MAP_CLOSURES, label)
    assert "skipped kitti:sequences/00: not consecutive scans (74.2 m between scans 4 and 5" in mc.note
    assert len(mc.per_sequence) == 4 and all(s["maps"] == 1 for s in mc.per_sequence.values())  # 02-08: 5 frames each
    assert mc.f1_max is None and mc.ms_per_scan > 0  # no revisits to score; its time is still measured

    written = write_report(results, tmp_path / "out")
    table = (tmp_path / "out" / "results.md").read_text()
    for method in (REFERENCE, HISTOGRAM, MAP_CLOSURES):
        assert f"| {method} | {label} |" in table
    assert "| scan_context | sequences | — | — | — | — | 1.000 | 1.000 |" in table  # F1max, R@1, reverse, separation: none
    stored = json.loads((tmp_path / "out" / "results.json").read_text())
    assert {f["method"] for f in stored["figures"]} == {REFERENCE, HISTOGRAM, MAP_CLOSURES}
    assert any(p.name.startswith("recall_at_n_") and p.stat().st_size > 1000 for p in written)


def test_scan_context_distances_are_its_column_shift_distance_not_l2(real_data: Path, tmp_path: Path) -> None:
    sequence = open_dataset(str(real_data / "kitti_odometry" / "sequences" / "00"))[0]
    model = build_methods(EvalConfig(data=("x",), map_closures=False))[0].model
    descriptors = describe(model, PreparedCache(tmp_path, model), sequence)
    d = distance_matrix(model, descriptors)
    for i, j in ((0, 1), (4, 8), (8, 0)):
        assert d[i, j] == pytest.approx(float(model.distance(descriptors[i], descriptors[j:j + 1])[0][0]), abs=1e-6)
    l2 = np.linalg.norm(descriptors[0] - descriptors[1])
    assert abs(d[0, 1] - l2) > 0.1 and d.min() >= 0 and d.max() <= 1.0  # 1 - cosine, not metres of height
    np.testing.assert_allclose(d, d.T)


def test_simulated_loop_scan_context_and_histogram_close_the_loop(tmp_path: Path) -> None:
    config = EvalConfig(data=("sim:0:vlp16:loop",), exclusion_window_s=5.0, timing_scans=3, map_closures=False,
                        data_options={"sim": {"scans": 100, "spacing": 2.0, "camera": False}})
    results = evaluate(config, progress=False, cache_root=tmp_path / "cache")
    label = results.datasets[0].label
    sc = results.figure(REFERENCE, label)
    name, = sc.per_sequence
    assert sc.per_sequence[name]["revisits"] > 5
    assert sc.f1_max is not None and sc.f1_max > 0.8 and sc.recall_at_1 > 0.8
    assert sc.ar1 is None  # one sequence: loop closure only
    histogram = results.figure(HISTOGRAM, label)
    assert histogram.f1_max is not None and 0.0 <= histogram.f1_max <= 1.0
    assert histogram.per_sequence[name]["revisits"] == sc.per_sequence[name]["revisits"]
    written = write_report(results, tmp_path / "out")
    assert any(p.name.startswith("pr_") and p.stat().st_size > 1000 for p in written)


NEEDS_MAP_CLOSURES = pytest.mark.skipif(importlib.util.find_spec("map_closures.voxel_map") is None,
                                        reason="map-closures >= 2.1 (numpy >= 2.1) is not installed")


@NEEDS_MAP_CLOSURES
def test_map_closures_builds_local_maps_and_gives_each_scan_one_candidate() -> None:
    sequence, = open_dataset("sim:1:vlp16:tour", options={"sim": {"scans": 30, "camera": False}})
    outcome = map_closures_sequence(sequence, map_length_m=5.0, exclusion_window_s=1.0, progress=False)
    assert outcome.maps >= 5  # ~30 m in local maps of 5 m
    assert outcome.map_spans[0][0] == 0 and outcome.map_spans[-1][1] == len(sequence)
    assert all(a[1] - 1 == b[0] for a, b in zip(outcome.map_spans, outcome.map_spans[1:], strict=False))
    assert outcome.ms_per_scan > 0  # odometry + maps + matching
    older = (sequence.stamps_ns[None, :] < sequence.stamps_ns[:, None] - 1_000_000_000).any(axis=1)
    assert np.array_equal(np.isfinite(outcome.distance).sum(axis=1), older.astype(int))  # one candidate per scan


class _Parked(PlaceSequence):
    """A robot that stands still for a minute: every scan after the window revisits the first ones."""

    name, group = "parked", "parked"

    def __init__(self) -> None:
        self.stamps_ns = np.arange(61, dtype=np.int64) * 1_000_000_000
        self.poses = np.tile(np.eye(4), (61, 1, 1))

    def scan(self, i: int) -> Scan:
        raise NotImplementedError


@NEEDS_MAP_CLOSURES
def test_map_closures_scans_without_a_closure_are_never_reported() -> None:
    sequence = _Parked()
    distance = np.full((61, 61), np.inf)
    distance[30:, 0] = NO_MATCH_DISTANCE  # the placeholder sits on a true place here
    distance[45, 3] = 1.0 / (1.0 + 20)  # one real closure
    fig = Figures(MAP_CLOSURES, "parked")
    config = EvalConfig(data=("x",), exclusion_window_s=29.5)
    loop_closure(fig, [sequence], [distance], config, unreported=NO_MATCH_DISTANCE)
    assert fig.per_sequence["parked"]["revisits"] == 31
    assert fig.recall_at_1 == pytest.approx(1 / 31) and fig.f1_max == pytest.approx(2 / 32)  # P 1, R 1/31
    plain = Figures(MAP_CLOSURES, "parked")
    loop_closure(plain, [sequence], [distance], config)
    assert plain.recall_at_1 == 1.0  # what the placeholder would claim without `unreported`


def _pointnetvlad_fixture(root: Path, unit: float = 1.0, azimuth_deg: float = 360.0) -> None:
    """Two runs past six places: each place a cloud of its own extent and height; run b sees it again with noise.
    unit: metres per fixture unit; azimuth_deg: how much of the horizon the clouds cover (about x)."""
    rng = np.random.default_rng(1)
    base = 1_400_000_000_000_000
    clouds = []
    for k in range(6):
        r = (0.15 + 0.12 * k) * np.sqrt(rng.uniform(0, 1, 4096))
        a = np.radians(rng.uniform(-azimuth_deg / 2, azimuth_deg / 2, 4096))
        z = rng.uniform(-0.1, 0.05 + 0.08 * (5 - k), 4096)
        clouds.append(np.stack([r * np.cos(a), r * np.sin(a), z], axis=1) * unit)
    for run, shift in (("run_a", 0.0), ("run_b", 2.0)):
        folder = root / run / "pointcloud_20m"
        folder.mkdir(parents=True)
        lines = ["timestamp,northing,easting"]
        for k, cloud in enumerate(clouds):
            stamp = base + (k + (100 if shift else 0)) * 1_000_000
            lines.append(f"{stamp},{5735000.0 + 100.0 * k + shift},{620000.0}")
            noisy = cloud + (rng.normal(0, 0.003, cloud.shape) if shift else 0.0)
            noisy.astype("<f8").tofile(folder / f"{stamp}.bin")
        (root / run / "pointcloud_locations_20m.csv").write_text("\n".join(lines) + "\n")


def test_lpr_eval_command_on_pointnetvlad_runs_queries_one_run_against_the_other(tmp_path: Path,
                                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LPR_CACHE_DIR", str(tmp_path / "cache"))
    _pointnetvlad_fixture(tmp_path / "oxford")
    parser = argparse.ArgumentParser()
    eval_command.add_arguments(parser)
    args = parser.parse_args(["--data", str(tmp_path / "oxford"), "--out", str(tmp_path / "out"), "--timing-scans", "2",
                              "--data-option", "pointnetvlad.scale_m=25", "--no-progress"])
    assert eval_command.run(args) == 0
    stored = json.loads((tmp_path / "out" / "results.json").read_text())
    assert stored["datasets"][0]["retrieval_mode"] == "runs"
    figures = {f["method"]: f for f in stored["figures"]}
    assert figures[REFERENCE]["ar1"] == 1.0 and figures[HISTOGRAM]["ar1"] == 1.0  # every place found in the other run
    assert len(figures[HISTOGRAM]["recall_at_n"]) == 25
    assert "not consecutive scans" in figures[MAP_CLOSURES]["note"]  # submaps 100 m apart
    assert (tmp_path / "out" / "recall_at_n_oxford.png").is_file()


def test_untrained_network_and_its_histogram_join_the_table(tmp_path: Path) -> None:
    root = tmp_path / "oxford"
    _pointnetvlad_fixture(root)
    config = EvalConfig(models=("fgf_net",), checkpoints={"fgf_net": "none"}, data=(str(root),), timing_scans=1,
                        map_closures=False)
    methods = [m.name for m in build_methods(config)]
    assert methods == [REFERENCE, "fgf_net (untrained)", "histogram (fgf_net input)"]
    results = evaluate(config, progress=False, cache_root=tmp_path / "cache")
    untrained = results.figure("fgf_net (untrained)", "oxford")
    assert untrained.ar1 is not None and len(untrained.recall_at_n) == 25 and untrained.ms_per_scan > 0
    assert results.figure("histogram (fgf_net input)", "oxford").ar1 is not None


def test_yaw_views_0_chooses_for_each_datasets_sensor(tmp_path: Path) -> None:
    """The default yaw_views 0 chooses by each dataset's field of view: two views for whole sweeps, one for a sensor
    that sees 70 degrees, in one run with one model."""
    for name, azimuth in (("sweeps", 360.0), ("narrow", 70.0)):
        _pointnetvlad_fixture(tmp_path / name, unit=40.0, azimuth_deg=azimuth)
    config = EvalConfig(models=("fgf_net",), checkpoints={"fgf_net": "none"}, timing_scans=1, map_closures=False,
                        data=(str(tmp_path / "sweeps"), str(tmp_path / "narrow")))
    results = evaluate(config, progress=False, cache_root=tmp_path / "cache")
    assert "yaw_views 0 chose 2" in results.figure("fgf_net (untrained)", "sweeps").note
    assert "yaw_views 0 chose 1" in results.figure("fgf_net (untrained)", "narrow").note
    assert results.figure("fgf_net (untrained)", "narrow").ar1 is not None


def test_a_parameter_override_reaches_the_model_and_its_untrained_network(tmp_path: Path) -> None:
    root = tmp_path / "oxford"
    _pointnetvlad_fixture(root)
    parser = argparse.ArgumentParser()
    eval_command.add_arguments(parser)
    args = parser.parse_args(["--models", "fgf_net", "--checkpoint", "fgf_net=none", "--data", str(root), "--out",
                              str(tmp_path / "out"), "-p", "fgf_net:yaw_views=1", "-p", "top_k=5"])
    params = eval_command.model_params(args.param)
    assert params == {"fgf_net": {"yaw_views": 1}, "": {"top_k": 5}}
    config = EvalConfig(models=("fgf_net",), checkpoints={"fgf_net": "none"}, data=(str(root),),
                        params={"fgf_net": {"yaw_views": 1}}, map_closures=False)
    shipped_views = build_methods(EvalConfig(models=("fgf_net",), checkpoints={"fgf_net": "none"}, data=(str(root),),
                                             map_closures=False))[1].model
    untrained = build_methods(config)[1]
    assert untrained.model is not None and untrained.model.yaw_views == 1 != shipped_views.yaw_views  # config: 0
    assert "yaw_views=1" in untrained.note
    with pytest.raises(ConfigError, match="mpoe_net"):  # a model --models does not name
        build_methods(EvalConfig(models=("fgf_net",), data=(str(root),), params={"mpoe_net": {"yaw_views": 1}}))
    with pytest.raises(ConfigError, match="yaw_views"):  # out of range: the node's own check
        build_methods(EvalConfig(models=("fgf_net",), data=(str(root),), params={"": {"yaw_views": 9}}))
    with pytest.raises(ConfigError, match="names no parameter"):
        eval_command.model_params(["fgf_net:=1"])


def test_revisits_driven_the_other_way_are_scored_on_their_own() -> None:
    """Out along a street and back: the way back revisits every place facing the other way."""
    from lpr_core.eval.metrics import loop_closure_pr

    out = np.arange(0.0, 100.0, 2.0)
    x = np.concatenate([out, out[::-1]])
    positions = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    yaw = np.concatenate([np.zeros_like(out), np.full_like(out, np.pi)])
    stamps_ns = (np.arange(len(x)) * 1e9).astype(np.int64)
    place = positions[:, :1] / 10.0  # a descriptor that knows the place whatever the heading
    heading = np.concatenate([place, np.cos(yaw)[:, None] * 10.0], axis=1)  # ... and one that sees the heading first
    found = loop_closure_pr(place, positions, stamps_ns, exclusion_window_s=5.0, yaw=yaw)
    blind = loop_closure_pr(heading, positions, stamps_ns, exclusion_window_s=5.0, yaw=yaw)
    assert found.reverse_revisits == blind.reverse_revisits > 30
    assert found.reverse_recall_at_1 == 1.0 and found.recall_at_1 == 1.0
    assert blind.reverse_recall_at_1 < 0.2  # its top-1 is an older scan of the way back, far from the query
    assert loop_closure_pr(place, positions, stamps_ns, exclusion_window_s=5.0).reverse_recall_at_1 is None
    same_way = loop_closure_pr(place, positions, stamps_ns, exclusion_window_s=5.0, yaw=np.zeros_like(x))
    assert same_way.reverse_revisits == 0 and same_way.reverse_recall_at_1 is None


def test_separation_says_whether_a_distance_threshold_can_tell_true_from_false_matches() -> None:
    """Out and back along one street, then along a new street 200 m away: the way back has true top-1 matches, the
    new street only false ones. A descriptor that knows places separates them; one that sees the new street as the old
    one, and the way back a little off, puts the false matches nearer (the real hku_mb sequence does that)."""
    from lpr_core.eval.metrics import loop_closure_pr, top1_separation

    assert top1_separation(np.array([0.1, 0.2]), np.array([0.3, 0.4])) == 1.0
    assert top1_separation(np.array([0.3, 0.4]), np.array([0.1, 0.2])) == 0.0
    assert top1_separation(np.array([0.2]), np.array([0.2])) == 0.5
    assert top1_separation(np.array([]), np.array([0.2])) is None
    out = np.arange(0.0, 100.0, 2.0)
    x = np.concatenate([out, out[::-1], out])
    y = np.concatenate([np.zeros(2 * len(out)), np.full(len(out), 200.0)])
    positions = np.stack([x, y, np.zeros_like(x)], axis=1)
    stamps_ns = (np.arange(len(x)) * 1e9).astype(np.int64)
    place = positions[:, :2] / 10.0
    knows = loop_closure_pr(place, positions, stamps_ns, exclusion_window_s=5.0)
    confused = place.copy()
    confused[:, 1] = 0.0  # the new street looks like the old one ...
    confused[len(out):2 * len(out), 1] = 1.0  # ... and the way back a little off
    fooled = loop_closure_pr(confused, positions, stamps_ns, exclusion_window_s=5.0)
    assert knows.recall_at_1 == fooled.recall_at_1 == 1.0
    assert knows.separation == 1.0 and fooled.separation == 0.0


def test_several_retrieval_radii_in_one_run_give_each_radius_its_own_figures(tmp_path: Path,
                                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LPR_CACHE_DIR", str(tmp_path / "cache"))
    _pointnetvlad_fixture(tmp_path / "oxford")  # run_b's submaps lie 2 m from run_a's, 100 m apart along the run

    def lpr_eval(out: str, *radii: str) -> dict:
        parser = argparse.ArgumentParser()
        eval_command.add_arguments(parser)
        args = parser.parse_args(["--data", str(tmp_path / "oxford"), "--out", str(tmp_path / out), "--timing-scans", "1",
                                  "--data-option", "pointnetvlad.scale_m=25", "--no-progress", "--no-map-closures",
                                  "--retrieval-m", *radii])
        assert eval_command.run(args) == 0
        return {f["method"]: f for f in json.loads((tmp_path / out / "results.json").read_text())["figures"]}

    several = lpr_eval("several", "25", "3", "1.5")
    alone = lpr_eval("alone", "3")
    for method in (REFERENCE, HISTOGRAM):
        assert several[method]["ar1_at_m"]["3"] == [alone[method]["ar1"], alone[method]["ar1_percent"]]
        assert len(several[method]["recall_at_n"]) == 25 and several[method]["ar1"] == 1.0  # the first radius's
        assert "1.5" not in several[method]["ar1_at_m"]  # no submap of the other run lies within 1.5 m
    table = (tmp_path / "several" / "results.md").read_text()
    assert "| AR@1 / AR@1% (3 m) | AR@1 / AR@1% (1.5 m) | ms/scan |" in table
    assert f"| {several[REFERENCE]['ar1']:.3f} | 1.000 | 1.000 / 1.000 | — / — |" in table
