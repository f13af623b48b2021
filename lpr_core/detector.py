"""LoopClosureDetector: the one object the live node and `lpr replay` both drive.

    scan -> keyframe policy -> model.prepare -> describe -> (novel?) -> query the database (older than the
         exclusion window) -> re-rank with the model's distance -> candidates under the threshold
         -> verify each against its stored cloud (ICP) until one is accepted -> rate limit -> add the keyframe

Time is message time: the exclusion window and the loop rate compare header stamps, never the wall clock, so a
bag replayed faster than real time gives what the live node gave.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from lpr_core.config import DetectorConfig
from lpr_core.database import DatabaseSchema, KeyframeDatabase, SchemaMismatchError, open_database
from lpr_core.errors import ConfigError
from lpr_core.geometry import azimuth_coverage_deg
from lpr_core.loops import LoopCandidate
from lpr_core.models import DescriptorModel, load_model
from lpr_core.models.torch_model import AUTO_VIEW_CHOICES, AUTO_VIEWS, NARROW_FOV_DEG, views_for_field_of_view
from lpr_core.queueing import PoseBuffer
from lpr_core.scan import Scan

Warn = Callable[[str], None]
HELD = "held:"  # how the reason of a verified loop that loop_consistency held back begins
# yaw_views 0 chose fewer views than a whole sweep gets from the first keyframe's scan: so many keyframes more may
# still show a whole sweep (a spinning sensor's driver can start with a part sweep) and choose again
AUTO_VIEWS_REVIEW_KEYFRAMES = 10


def redescribed(source: KeyframeDatabase, model: DescriptorModel, schema: DatabaseSchema,
                index: str = "kdtree") -> tuple[KeyframeDatabase, int]:
    """`source`'s keyframes described again by `model` from their stored clouds, with their ids, stamps, poses and
    sessions, in a new database of `schema`; and how many were left out for want of a stored cloud."""
    target = KeyframeDatabase(schema, index=index)
    missing, session = 0, None
    for i in range(len(source)):
        keyframe, cloud = source.keyframe(i), source.cloud(i)
        if cloud is None:
            missing += 1
            continue
        if session is not None and keyframe.session != session:
            target.start_new_session()
        session = keyframe.session
        descriptor = model.describe([model.prepare(Scan(cloud, stamp_ns=keyframe.stamp_ns))])[0]
        target.add(descriptor, keyframe.stamp_ns, keyframe.keyframe_id, pose=keyframe.pose,
                   key=model.key(descriptor[None])[0], cloud=cloud)
    return target, missing


@dataclass
class ScanResult:
    """What one scan produced. keyframe_id is None when the policy skipped the scan or it was rejected.
    candidates: every candidate the descriptor stage found and verification judged (accepted or not);
    loops: the accepted ones that are published."""

    keyframe_id: int | None = None
    candidates: list[LoopCandidate] = field(default_factory=list)
    rejected: str | None = None  # why the scan could not be used
    skipped: str | None = None  # why the scan is not a keyframe (policy, not novel)
    new_session: str | None = None  # the clock jumped back: why a new session started
    pose: np.ndarray | None = None  # the LiDAR's odometry pose at the stamp, if known
    seconds: dict[str, float] = field(default_factory=dict)  # per stage

    @property
    def loops(self) -> list[LoopCandidate]:
        return [c for c in self.candidates if c.accepted]


class KeyframePolicy:
    """Without odometry every n-th scan is a keyframe; with odometry (keyframe_distance_m > 0) a scan is one
    when the LiDAR moved keyframe_distance_m or turned keyframe_rotation_deg since the last keyframe."""

    def __init__(self, config: DetectorConfig) -> None:
        self.every_n = config.keyframe_every_n
        self.distance_m = config.keyframe_distance_m
        self.rotation_rad = np.radians(config.keyframe_rotation_deg)
        self.count = 0
        self.last_pose: np.ndarray | None = None

    def is_keyframe(self, pose: np.ndarray | None) -> bool:
        self.count += 1
        if pose is not None and self.distance_m > 0:
            if self.last_pose is None:
                return True
            moved = np.linalg.norm(pose[:3, 3] - self.last_pose[:3, 3])
            turn = np.arccos(np.clip((np.trace(self.last_pose[:3, :3].T @ pose[:3, :3]) - 1) / 2, -1, 1))
            return bool(moved >= self.distance_m or (self.rotation_rad > 0 and turn >= self.rotation_rad))
        return (self.count - 1) % self.every_n == 0

    def accepted(self, pose: np.ndarray | None) -> None:
        """Record that the scan became a keyframe (a rejected scan does not reset the distance)."""
        self.last_pose = pose


def _stderr(text: str) -> None:
    print(f"warning: {text}", file=sys.stderr)


def _note(text: str) -> None:
    print(f"note: {text}", file=sys.stderr)


def distance_threshold(config: DetectorConfig, model: DescriptorModel) -> float:
    """The threshold a candidate's descriptor distance must stay under: the configured one, or (0 configured)
    the one calibrated on validation data and recorded in the learned model's checkpoint."""
    if config.distance_threshold > 0:
        return config.distance_threshold
    calibrated = getattr(model, "calibrated_threshold", None)
    if calibrated is None:
        raise ConfigError(f"model {model.name} has no calibrated distance_threshold in its checkpoint "
                          f"({getattr(model, 'weights', None) or 'no weights'}): set distance_threshold")
    return calibrated


class LoopClosureDetector:
    """Keyframe database + model + preprocessing + verification, configured by one DetectorConfig."""

    def __init__(self, config: DetectorConfig, database: KeyframeDatabase | None = None,
                 model: DescriptorModel | None = None, warn: Warn = _stderr, inform: Warn = _note) -> None:
        self.config = config
        self.model: DescriptorModel = load_model(config, warn) if model is None else model
        self.warn, self.inform = warn, inform
        self._field_of_view_checked = False
        self._views_review = 0  # keyframes left in which yaw_views 0 may still choose more views (_review_views)
        self.threshold = self._threshold(config)
        self.policy = KeyframePolicy(config)
        self.verification = config.verification_config() if config.verification == "icp" else None
        self._last_descriptor: np.ndarray | None = None
        self._last_loop_stamp_ns: int | None = None
        self._last_stamp_ns: int | None = None
        self._travelled: dict[int, float] = {}  # keyframe id -> odometry distance driven before it (this session)
        self._travelled_m = 0.0
        self._last_keyframe_pose: np.ndarray | None = None
        self._verified_loops: list[tuple[int, int, int]] = []  # (keyframe id, match id, match session), recent ones
        self.use_database(database if database is not None else KeyframeDatabase(self.schema(), index=config.database_index))
        if self.views_pending and len(self.database):
            self._take_views_of(self.database.schema)

    @classmethod
    def open(cls, config: DetectorConfig, warn: Warn = _stderr, inform: Warn = _note) -> tuple[LoopClosureDetector, str | None]:
        """A detector with the database at config.database_path loaded (empty when the file does not exist).
        A corrupt file is moved aside and the detector starts empty: the returned note says so. A database of
        another model or preprocessing raises DatabaseError rather than being discarded. With yaw_views 0 a saved
        database's keyframes say the count (the one they were described with); an empty one leaves it to the scans."""
        detector = cls(config, warn=warn, inform=inform)
        if not config.database_path:
            return detector, None
        if not detector.views_pending:
            database, note = open_database(config.database_path, detector.schema(), index=config.database_index)
        else:
            database, note = detector._open_for_any_views(config.database_path)
        detector.use_database(database)
        return detector, note

    @property
    def views_pending(self) -> bool:
        """yaw_views 0 (auto) and no scan or database has chosen the count yet."""
        return getattr(self.model, "yaw_views", 1) == AUTO_VIEWS

    def _threshold(self, config: DetectorConfig) -> float | None:
        """distance_threshold for the model's yaw_views; while yaw_views 0 has not chosen yet, None once each count it
        can choose has one (a ConfigError naming the count that has none, at start rather than at the first scan)."""
        if not self.views_pending:
            return distance_threshold(config, self.model)
        for views in AUTO_VIEW_CHOICES:
            with self.model.trying_yaw_views(views):  # type: ignore[attr-defined]
                try:
                    distance_threshold(config, self.model)
                except ConfigError as exc:
                    raise ConfigError(f"{exc} (yaw_views 0 may choose {views} views: `lpr calibrate --model "
                                      f"{self.model.name} --yaw-views {views}` adds its threshold)") from None
        return None

    def _settle_views(self, views: int, why: str) -> None:
        """yaw_views 0 chose `views`: describe with it from now on, at its calibrated threshold."""
        self.model.choose_yaw_views(views)  # type: ignore[attr-defined]
        self.threshold = distance_threshold(self.config, self.model)
        if not len(self.database):  # nothing described yet: the empty database takes the chosen count's schema
            self.use_database(KeyframeDatabase(self.schema(), index=self.config.database_index))
        self.inform(f"yaw_views 0 (auto) chose {views}: {why}")

    def _take_views_of(self, schema: DatabaseSchema) -> None:
        """yaw_views 0 and a database with keyframes: continue with the count they were described with."""
        for views in AUTO_VIEW_CHOICES:
            with self.model.trying_yaw_views(views):  # type: ignore[attr-defined]
                described_so = self.schema() == schema
            if described_so:
                self._settle_views(views, "the database's keyframes were described with it")
                return
        raise SchemaMismatchError(f"the database was built by {schema.describe()}; this node runs {self.model.name} "
                                  f"with yaw_views 0, which describes with {' or '.join(map(str, AUTO_VIEW_CHOICES))} views")

    def _open_for_any_views(self, path: str) -> tuple[KeyframeDatabase, str | None]:
        """open_database for yaw_views 0: the schema of whichever count the saved keyframes were described with."""
        mismatch: SchemaMismatchError | None = None
        for views in AUTO_VIEW_CHOICES:
            with self.model.trying_yaw_views(views):  # type: ignore[attr-defined]
                schema = self.schema()
            try:
                database, note = open_database(path, schema, index=self.config.database_index)
            except SchemaMismatchError as exc:
                mismatch = exc
                continue
            if len(database):
                self._settle_views(views, f"the keyframes in {path} were described with it")
            return database, note
        assert mismatch is not None
        raise SchemaMismatchError(f"{mismatch} (yaw_views 0: tried {' and '.join(map(str, AUTO_VIEW_CHOICES))} views)")

    def use_database(self, database: KeyframeDatabase) -> None:
        """Match against (and add to) this database; keyframe ids continue after its largest."""
        self.database = database
        self._index_of_id = {int(k): i for i, k in enumerate(database.keyframe_ids())}
        self.next_id = database.next_keyframe_id()
        self._last_descriptor = None

    def schema(self) -> DatabaseSchema:
        """What a database must have been built with to be usable by this detector."""
        return DatabaseSchema(
            model=self.model.name,
            descriptor_shape=tuple(self.model.descriptor_shape),
            key_dim=self.model.key_dim,
            preprocessing_hash=self.model.schema_digest(),
        )

    # What a database is built with: a runtime change of these would mix descriptors, clouds or files.
    FIXED_AT_START = ("model", "checkpoint", "device", "num_threads", "preprocessing", "model_params", "database_path",
                      "database_index", "verification", "camera_slop_s", "camera_extrinsic", "lidar_extrinsic")

    def reconfigure(self, config: DetectorConfig) -> None:
        """Adopt a validated config between two scans: threshold, top_k, exclusion window, keyframe policy (its count
        and last keyframe pose kept), novelty, loop rate, min_points and the ICP thresholds. ConfigError when it
        changes what the database is built with (FIXED_AT_START, icp.voxel_size_m)."""
        changed = [name for name in self.FIXED_AT_START if getattr(config, name) != getattr(self.config, name)]
        old_voxel, new_voxel = (c.verification_config().voxel_size_m for c in (self.config, config))
        if old_voxel != new_voxel:
            changed.append("icp.voxel_size_m")
        if changed:
            raise ConfigError(f"{', '.join(changed)} cannot change while running: the keyframe database is built with them")
        threshold = self._threshold(config)
        verification = config.verification_config() if config.verification == "icp" else None
        policy = KeyframePolicy(config)
        policy.count, policy.last_pose = self.policy.count, self.policy.last_pose
        self.config, self.threshold, self.verification, self.policy = config, threshold, verification, policy

    def save(self, path: str | None = None) -> None:
        """Write the database atomically to path (default: config.database_path)."""
        target = path or self.config.database_path
        if target:
            self.database.save(target)

    def process(self, scan: Scan, odometry: PoseBuffer | None = None) -> ScanResult:
        """Run one scan through the pipeline. odometry: the LiDAR's odometry poses, if any (pose at the stamp for
        the keyframe policy and the stored pose; the motion during the sweep for deskewing)."""
        pose = odometry.pose_at(scan.stamp_ns) if odometry is not None else None
        result = ScanResult(pose=pose)
        if self._last_stamp_ns is not None and scan.stamp_ns < self._last_stamp_ns:
            result.new_session = self.start_new_session(scan.stamp_ns)
        self._last_stamp_ns = scan.stamp_ns
        if not self.policy.is_keyframe(pose):
            result.skipped = "keyframe policy"
            return result
        if self.model.needs_camera and scan.camera is None:
            result.rejected = f"model {self.model.name} needs a camera image with the scan, and none arrived"
            return result
        t0 = time.perf_counter()
        prepared = self.model.prepare(scan)
        t1 = time.perf_counter()
        result.seconds["preprocess"] = t1 - t0
        if len(prepared.points) < self.config.min_points:
            invalid = f", {scan.dropped_invalid} NaN/inf dropped" if scan.dropped_invalid else ""
            result.rejected = (f"only {len(prepared.points)} valid points after preprocessing "
                               f"(min_points is {self.config.min_points}; {len(scan)} decoded{invalid})")
            return result
        reviewing = self._field_of_view_checked and self._views_review > 0
        if not self._field_of_view_checked:
            self._field_of_view_checked = True
            self._check_field_of_view(scan)
        elif reviewing:
            self._review_views(scan)
        descriptor = self.model.describe([prepared])[0]
        key = self.model.key(descriptor[None])[0]
        t2 = time.perf_counter()
        result.seconds["describe"] = t2 - t1
        if pose is None and self._not_novel(descriptor):
            result.skipped = "not novel"
            return result
        keyframe_id = self.next_id
        result.candidates = self.find_loops(descriptor, key, scan.stamp_ns, keyframe_id)
        t3 = time.perf_counter()
        result.seconds["query"] = t3 - t2
        cloud = self.keyframe_cloud(scan, odometry) if self.verification is not None else None
        if self._rate_limited(scan.stamp_ns):  # LIO-SAM takes one loop a second: no need to verify more
            reason = f"loop rate above max_loop_rate_hz {self.config.max_loop_rate_hz:g}"
            result.candidates = [replace(c, accepted=False, reason=reason) for c in result.candidates]
        elif result.candidates and cloud is not None:
            result.candidates = self.verify(result.candidates, cloud, pose)
        if pose is None and self.config.loop_consistency > 0:
            result.candidates = self.consistent(result.candidates, keyframe_id)
        if any(c.accepted for c in result.candidates):
            self._last_loop_stamp_ns = scan.stamp_ns
        result.seconds["verify"] = time.perf_counter() - t3
        self._index_of_id[keyframe_id] = self.database.add(descriptor, scan.stamp_ns, keyframe_id, pose=pose, key=key,
                                                           cloud=cloud)
        self.next_id += 1
        if pose is not None:  # distance driven along the keyframes' odometry (for the drift allowance)
            if self._last_keyframe_pose is not None:
                self._travelled_m += float(np.linalg.norm(pose[:3, 3] - self._last_keyframe_pose[:3, 3]))
            self._travelled[keyframe_id] = self._travelled_m
            self._last_keyframe_pose = pose
        self.policy.accepted(pose)
        self._last_descriptor = descriptor
        if reviewing and self._views_review:  # keyframes use up the review, not scans of a robot standing still
            self._views_review -= 1
        result.keyframe_id = keyframe_id
        return result

    def settle_views(self, points: np.ndarray) -> None:
        """yaw_views 0 still to choose: choose the count by the field of view of a scan's points (sensor frame)."""
        if self.views_pending:
            seen = azimuth_coverage_deg(points)
            views = views_for_field_of_view(seen)
            self._settle_views(views, f"the sensor sees about {seen:.0f} degrees of azimuth "
                                      f"({'at least' if views > 1 else 'less than'} {NARROW_FOV_DEG:g})")
            self._views_review = AUTO_VIEWS_REVIEW_KEYFRAMES if views < max(AUTO_VIEW_CHOICES) else 0

    def _review_views(self, scan: Scan) -> None:
        """yaw_views 0 chose fewer views from the first keyframe's scan than a whole sweep gets. A spinning sensor's
        driver can start with a part sweep: if a keyframe among the next AUTO_VIEWS_REVIEW_KEYFRAMES sees a whole
        sweep, choose again and describe the keyframes so far again from their stored clouds (process() counts the
        keyframes down)."""
        seen = azimuth_coverage_deg(scan.points)
        views = views_for_field_of_view(seen)
        chosen = int(self.model.yaw_views)  # type: ignore[attr-defined]
        if views <= chosen:
            return
        self._views_review = 0
        why = (f"this keyframe's scan sees about {seen:.0f} degrees of azimuth, the first one's less than "
               f"{NARROW_FOV_DEG:g} (a part sweep)")
        if any(self.database.cloud(i) is None for i in range(len(self.database))):
            self.warn(f"yaw_views 0 chose {chosen} at the first keyframe, but {why}; the keyframes so far have no stored "
                      f"cloud to describe again (verification: none), so it stays {chosen}: set yaw_views: {views} "
                      "for this sensor")
            return
        self.model.choose_yaw_views(views)  # type: ignore[attr-defined]
        self.threshold = distance_threshold(self.config, self.model)
        database, _ = redescribed(self.database, self.model, self.schema(), self.config.database_index)
        self.use_database(database)
        self.inform(f"yaw_views 0 (auto) chose {views} instead of {chosen}: {why}; the {len(database)} keyframes so far "
                    "were described again")

    def _check_field_of_view(self, scan: Scan) -> None:
        """At the first keyframe: yaw_views 0 chooses the count by the sensor's field of view; a set count above 1
        that turns the scan of a narrow field of view sensor gets a warning."""
        if self.views_pending:
            self.settle_views(scan.points)
            return
        views = int(getattr(self.model, "yaw_views", 1))
        if views <= 1:
            return
        seen = azimuth_coverage_deg(scan.points)
        if seen < NARROW_FOV_DEG:
            self.warn(f"yaw_views {views}, but the sensor sees only about {seen:.0f} degrees of azimuth: the scan turned "
                      f"by {360 / views:g} degrees faces what it never sees and only adds look-alike matches; set "
                      "yaw_views: 1 (or 0: chosen by the field of view) for this sensor (README, Loop closure on real "
                      "data: the Livox Avia's hku_mb)")

    def start_new_session(self, stamp_ns: int) -> str:
        """The clock jumped back (a bag looped, sim time reset): what came before becomes an earlier session, so
        the future is never matched against the past inside one session. Returns the warning to log."""
        previous = self._last_stamp_ns
        session = self.database.start_new_session()
        self.policy = KeyframePolicy(self.config)
        self._last_descriptor, self._last_loop_stamp_ns, self._last_keyframe_pose = None, None, None
        self._verified_loops = []
        return (f"the clock jumped back from {previous * 1e-9:.3f} s to {stamp_ns * 1e-9:.3f} s: "
                f"starting session {session} (earlier keyframes stay matchable across sessions)")

    def _not_novel(self, descriptor: np.ndarray) -> bool:
        """Within novelty_threshold of the last keyframe's descriptor: a robot standing still adds no keyframe."""
        if self.config.novelty_threshold <= 0 or self._last_descriptor is None:
            return False
        distance, _ = self.model.distance(descriptor, self._last_descriptor[None])
        return bool(distance[0] < self.config.novelty_threshold)

    def keyframe_cloud(self, scan: Scan, odometry: PoseBuffer | None) -> np.ndarray:
        """The scan's points for verification: deskewed with the per-point time and the odometry when both exist,
        cropped to the preprocessing range and voxel-downsampled."""
        from lpr_core.preprocess import crop_mask
        from lpr_core.verify import deskew, downsample_cloud

        points = scan.points
        motion = odometry.motion_during(scan.stamp_ns) if odometry is not None and scan.time is not None else None
        if motion is not None:
            points = deskew(points, scan.time, motion)
        pre = self.config.preprocessing
        points = points[crop_mask(points, pre.min_range_m, pre.max_range_m)]
        return downsample_cloud(points, self.verification.voxel_size_m)

    def verify(self, candidates: list[LoopCandidate], cloud: np.ndarray, pose: np.ndarray | None = None) -> list[LoopCandidate]:
        """Verify candidates best first against their stored clouds; stop at the first accepted one. With odometry,
        a candidate whose odometry places it farther than drift allows from where ICP puts it is refused (before ICP
        when even the most generous drift cannot bring it within max_translation_m), and one that odometry places
        nearby also gets the global seeds (FPFH + RANSAC, yaws) when the yaw hint's ICP fails."""
        from lpr_core.verify import verify_candidate

        judged = []
        for candidate in candidates:
            stored = self.database.cloud(self._index_of_id[candidate.match_id])
            if stored is None:
                judged.append(replace(candidate, accepted=False, reason="match keyframe has no stored cloud"))
                continue
            odometry = self._odometry_offset(candidate, pose)
            if odometry is not None and np.linalg.norm(odometry[0]) - odometry[1] > self.verification.max_translation_m:
                judged.append(replace(candidate, accepted=False, reason=f"odometry puts the keyframes "
                                      f"{np.linalg.norm(odometry[0]):.1f} m apart (drift allows {odometry[1]:.1f} m)"))
                continue
            yaw = candidate.yaw_rad if np.isfinite(candidate.yaw_rad) else None
            # a candidate odometry places nearby is worth the global seeds when the descriptor's yaw hint fails
            settings = self.verification if odometry is None else replace(self.verification, global_fallback=True)
            v = verify_candidate(cloud, stored, settings, yaw_hint=yaw)
            accepted, reason = v.accepted, v.reason
            disagreement = np.linalg.norm(v.T_match_query[:3, 3] - odometry[0]) if odometry is not None else 0.0
            if accepted and odometry is not None and disagreement > odometry[1]:
                accepted, reason = False, f"ICP and odometry disagree by {disagreement:.1f} m (drift allows {odometry[1]:.1f} m)"
            judged.append(replace(candidate, fitness=v.fitness, inlier_rmse=v.inlier_rmse, T_match_query=v.T_match_query,
                                  covariance=v.covariance, accepted=accepted, reason=reason))
            if accepted:
                break
        return judged

    def consistent(self, candidates: list[LoopCandidate], keyframe_id: int) -> list[LoopCandidate]:
        """Without odometry (no drift check): an accepted loop stays accepted only when one of the loop_consistency
        keyframes before this one also had an accepted (or held) loop to a match within loop_consistency keyframes
        of this one's, in the same session; otherwise it is held back, and it still counts for the next keyframe.
        A revisit gives loops from several keyframes in a row to neighbouring matches; a false loop comes alone."""
        accepted = next((c for c in candidates if c.accepted), None)
        n = self.config.loop_consistency
        recent = [loop for loop in self._verified_loops if keyframe_id - loop[0] <= n]
        if accepted is None:
            self._verified_loops = recent
            return candidates
        self._verified_loops = [*recent, (keyframe_id, accepted.match_id, accepted.match_session)]
        if any(abs(match - accepted.match_id) <= n and session == accepted.match_session for _, match, session in recent):
            return candidates
        held = replace(accepted, accepted=False, reason=f"{HELD} none of the {n} keyframes before had a loop within "
                       f"{n} keyframes of this match (loop_consistency, without odometry)")
        return [held if c is accepted else c for c in candidates]

    def _odometry_offset(self, candidate: LoopCandidate, pose: np.ndarray | None) -> tuple[np.ndarray, float] | None:
        """Where odometry puts the query keyframe in the match keyframe's frame (translation), and how far drift may
        have moved it: odometry_slack_m + odometry_drift x the distance driven between them. None without odometry for
        both, across sessions (their odometry frames differ) or with the check off."""
        if self.config.odometry_drift <= 0 or pose is None or candidate.match_session != candidate.query_session:
            return None
        match_pose = self.pose_of(candidate.match_id)
        driven = self._travelled.get(candidate.match_id)
        if match_pose is None or driven is None or not np.isfinite(match_pose).all():
            return None
        offset = (np.linalg.inv(match_pose) @ pose)[:3, 3]
        return offset, self.config.odometry_slack_m + self.config.odometry_drift * (self._travelled_m - driven)

    @property
    def candidate_threshold(self) -> float | None:
        """The descriptor distance under which candidates are reported: distance_threshold, or with verification on
        the looser candidate_threshold when it is set (ICP then decides). None until yaw_views 0 has chosen."""
        if self.threshold is None:
            return None
        if self.verification is not None and self.config.candidate_threshold > 0:
            return max(self.config.candidate_threshold, self.threshold)
        return self.threshold

    def _rate_limited(self, stamp_ns: int) -> bool:
        """Whether a loop at stamp_ns would exceed max_loop_rate_hz (message time) after the last accepted one."""
        if self.config.max_loop_rate_hz <= 0 or self._last_loop_stamp_ns is None:
            return False
        return 0 <= stamp_ns - self._last_loop_stamp_ns < round(1e9 / self.config.max_loop_rate_hz)

    def pose_of(self, keyframe_id: int) -> np.ndarray | None:
        """The odometry pose stored with a keyframe, if it had one."""
        index = self._index_of_id.get(keyframe_id)
        return None if index is None else self.database.keyframe(index).pose

    def find_loops(self, descriptor: np.ndarray, key: np.ndarray, stamp_ns: int, keyframe_id: int) -> list[LoopCandidate]:
        """Candidates older than the exclusion window, re-ranked by the model's distance, under the threshold (at most
        top_k, best first). At most one becomes the query's loop: the first verified one, or without verification
        the best."""
        before_ns = stamp_ns - round(self.config.exclusion_window_s * 1e9)
        shortlist = self.model.shortlist_size(self.config.top_k)
        matches = self.database.query(key, shortlist, before_stamp_ns=before_ns, query_stamp_ns=stamp_ns)
        if not matches:
            return []
        stored = self.database.descriptors([m.index for m in matches])
        distances, yaws = self.model.distance(descriptor, stored)
        order = np.argsort(distances, kind="stable")
        candidates = []
        session = self.database.session
        limit = self.candidate_threshold
        for i in order[: self.config.top_k]:
            if distances[i] >= limit:
                break
            m = matches[i]
            yaw = float(yaws[i]) if yaws is not None else float("nan")
            if self.verification is not None:
                accepted, reason = False, "not verified"
            else:  # descriptor only: the best candidate is the loop
                accepted, reason = (True, "ok") if not candidates else (False, "a better candidate was accepted")
            candidates.append(LoopCandidate(stamp_ns, m.stamp_ns, keyframe_id, m.keyframe_id, float(distances[i]), yaw,
                                            query_session=session, match_session=self.database.keyframe(m.index).session,
                                            accepted=accepted, reason=reason))
        return candidates
