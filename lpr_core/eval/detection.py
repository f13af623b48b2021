"""The node's detector (descriptor stage + geometric verification) over pose-labelled sequences, scored like the
live node would be: what it accepted, against the data's poses.

Each scan's pose (ground truth, or the sequence's estimated poses), or a drifting odometry made from it, or none, is
handed to the detector as its odometry, so keyframes carry poses (for relocalization), the odometry keyframe
policy applies and loops are checked against the odometry; `sessions` runs the sequences
one after the other as separate sessions of one database (a second recording of the same place), so loops into the
first session are relocalizations. A loop is true within tp_m of its match by the poses, false beyond fp_m.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from lpr_core.config import DetectorConfig
from lpr_core.datasets.base import PlaceSequence
from lpr_core.detector import HELD, LoopClosureDetector
from lpr_core.evaluation import LoopProtocol, revisit_mask
from lpr_core.loops import LoopCandidate
from lpr_core.queueing import PoseBuffer


@dataclass
class DetectionScores:
    true_loops: int = 0
    false_loops: int = 0
    ignored: int = 0  # between tp_m and fp_m
    rejected_true: int = 0  # candidates verification rejected whose match was true
    rejected_false: int = 0  # ... whose match was false
    held_true: int = 0  # verified loops loop_consistency held back whose match was true
    held_false: int = 0  # ... whose match was false
    queries: int = 0  # keyframes processed
    revisits: int = 0  # keyframes with an earlier keyframe (older than the exclusion window) within tp_m
    found_revisits: int = 0  # of those, how many got a true loop
    relocalized: int = 0  # keyframes of a later session with a true loop into an earlier one
    later_session_keyframes: int = 0
    seconds_per_scan: list[float] = field(default_factory=list)
    seconds_per_keyframe: list[float] = field(default_factory=list)  # the scans that became keyframes (query + ICP)
    threshold: float = 0.0  # the descriptor distance threshold the detector ran with (configured or calibrated)
    candidate_threshold: float = 0.0  # candidates up to this distance went to verification (= threshold without)

    @property
    def precision(self) -> float:
        reported = self.true_loops + self.false_loops
        return self.true_loops / reported if reported else float("nan")

    def text(self) -> str:
        ms = np.median(self.seconds_per_scan) * 1e3 if self.seconds_per_scan else float("nan")
        key = np.array(self.seconds_per_keyframe or [np.nan]) * 1e3
        reloc = (f", {self.relocalized} of {self.later_session_keyframes} later-session keyframes relocalized"
                 if self.later_session_keyframes else "")
        precision = "-" if np.isnan(self.precision) else f"{self.precision:.3f}"
        held = (f"; loop_consistency held back {self.held_true} true and {self.held_false} false loops"
                if self.held_true or self.held_false else "")
        return (f"{self.true_loops} true / {self.false_loops} false loops ({self.ignored} in the band), precision "
                f"{precision}; {self.found_revisits} of {self.revisits} revisiting keyframes found; verification "
                f"rejected {self.rejected_true} true and {self.rejected_false} false candidates{held}; {self.queries} keyframes, "
                f"{ms:.1f} ms/scan median, per keyframe {np.median(key):.1f} ms median and {np.percentile(key, 90):.1f} "
                f"ms p90{reloc}")


def drifted_poses(poses: np.ndarray, fraction: float) -> np.ndarray:
    """Poses as an odometry that drifts: every step's translation scaled by 1 + fraction and turned by a yaw bias of
    fraction / 10 rad per metre (2 %: 1.1 degrees per 100 m... of heading error growing along the path)."""
    from scipy.spatial.transform import Rotation

    out = np.empty_like(poses)
    out[0] = poses[0]
    for k in range(1, len(poses)):
        step = np.linalg.inv(poses[k - 1]) @ poses[k]
        metres = float(np.linalg.norm(step[:3, 3]))
        noisy = step.copy()
        noisy[:3, 3] *= 1.0 + fraction
        noisy[:3, :3] = Rotation.from_euler("z", fraction / 10 * metres).as_matrix() @ step[:3, :3]
        out[k] = out[k - 1] @ noisy
    return out


def detect_sequences(config: DetectorConfig, sequences: Sequence[PlaceSequence], sessions: bool = False,
                     tp_m: float = 3.0, fp_m: float = 20.0, odometry: str = "poses", drift: float = 0.02
                     ) -> tuple[DetectionScores, list[LoopCandidate]]:
    """Run one detector over the sequences in order (one database), and score every judged candidate against the
    sequences' poses. odometry: "poses" (the poses themselves), "drifted" (drifted_poses(poses, drift)) or "none"."""
    detector = LoopClosureDetector(config)
    positions: dict[int, np.ndarray] = {}  # keyframe id -> position (in the shared frame of the sequences' group)
    keyframe_stamps: list[int] = []  # each keyframe's stamp, position and whether it got a true loop, in order
    keyframe_positions: list[np.ndarray] = []
    keyframe_found: list[bool] = []
    session_of: dict[int, int] = {}
    scores = DetectionScores()
    judged: list[LoopCandidate] = []
    for n, sequence in enumerate(sequences):
        if n and sessions:
            detector.database.start_new_session()
        buffer = PoseBuffer(max_gap_ns=0)
        odometry_poses = drifted_poses(sequence.poses, drift) if odometry == "drifted" else sequence.poses
        for i in range(len(sequence)):
            scan = sequence.scan(i)
            buffer.add(scan.stamp_ns, odometry_poses[i])
            t0 = time.perf_counter()
            result = detector.process(scan, None if odometry == "none" else buffer)
            scores.seconds_per_scan.append(time.perf_counter() - t0)
            if result.keyframe_id is None:
                continue
            scores.seconds_per_keyframe.append(scores.seconds_per_scan[-1])
            scores.queries += 1
            positions[result.keyframe_id] = sequence.positions[i]
            found = False
            session_of[result.keyframe_id] = detector.database.session
            later = sessions and n > 0
            scores.later_session_keyframes += later
            relocalized = False
            for c in result.candidates:
                gap = float(np.linalg.norm(positions[c.query_id] - positions[c.match_id]))
                true, false = gap <= tp_m, gap > fp_m
                if c.accepted:
                    scores.true_loops += true
                    scores.false_loops += false
                    scores.ignored += not (true or false)
                    relocalized |= true and later and session_of[c.match_id] < session_of[c.query_id]
                    found |= true
                elif c.reason.startswith(HELD):  # verified, held back by loop_consistency
                    scores.held_true += true
                    scores.held_false += false
                elif np.isfinite(c.fitness):  # judged by verification (not merely ranked below the accepted one)
                    scores.rejected_true += true
                    scores.rejected_false += false
                judged.append(c)
            scores.relocalized += relocalized
            keyframe_stamps.append(scan.stamp_ns)
            keyframe_positions.append(sequence.positions[i])
            keyframe_found.append(found)
    if keyframe_stamps:  # revisits by the protocol lpr replay scores with: an older keyframe within tp_m
        revisit = revisit_mask(np.array(keyframe_positions), np.array(keyframe_stamps),
                               LoopProtocol(config.exclusion_window_s, tp_m, fp_m))
        scores.revisits, scores.found_revisits = int(revisit.sum()), int((revisit & np.array(keyframe_found)).sum())
    # what it ran with (with yaw_views 0: the threshold of the count the keyframes chose; none without keyframes)
    scores.threshold = detector.threshold if detector.threshold is not None else float("nan")
    scores.candidate_threshold = detector.candidate_threshold if detector.candidate_threshold is not None else float("nan")
    return scores, judged
