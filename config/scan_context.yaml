# Scan Context, the training-free baseline (gisbi-kim/scancontext): parameters of loop_closure_node and `lpr replay`.
# Use: loop_closure_node --ros-args --params-file config/scan_context.yaml  (or -p name:=value for one parameter)
/**:
  ros__parameters:
    model: scan_context
    checkpoint: ""
    device: cpu
    num_threads: 2                  # torch threads (learned models only)
    distance_threshold: 0.13        # reference SC threshold (typical 0.1-0.2); lower = fewer, surer candidates
    candidate_threshold: 0.2           # with verification: candidates up to this go to ICP (0: distance_threshold)
    exclusion_window_s: 30.0        # only keyframes older than this (message stamps) can match
    top_k: 3                        # descriptor candidates per query scan, verified best first until one is accepted
    keyframe_every_n: 1             # without odometry, every n-th scan becomes a keyframe
    keyframe_distance_m: 1.0        # with odometry: a keyframe after this much travel (LIO-SAM, hdl_graph_slam: 1-2 m) ...
    keyframe_rotation_deg: 10.0     # ... or this much rotation
    novelty_threshold: 0.05         # without odometry: a scan this close to the last keyframe (robot standing still) is skipped
    odometry_drift: 0.05            # with odometry: a loop may move a keyframe this fraction of the distance driven ...
    odometry_slack_m: 5.0           # ... plus this from where odometry puts it (odometry_drift 0: no check)
    loop_consistency: 0             # without odometry, N > 0: a verified loop is published only when one of the N keyframes
                                    # before also had one, to a match within N keyframes (hku_mb, no odometry, 2: FGF-Net
                                    # at 1 view 29 true / 13 false -> 28 / 5, Scan Context 8 / 7 -> 6 / 5); 0: off
    min_points: 100                 # scans with fewer valid points are rejected (counted in diagnostics)
    lidar_extrinsic: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # LiDAR pose in the odometry's child frame: x y z roll pitch yaw
    verification: icp               # icp: verify candidates geometrically (relative pose + covariance); none: descriptor only
    max_loop_rate_hz: 1.0           # at most this many published loops per second of message time (0: no limit)
    database_path: ""               # load at start, save atomically on shutdown and every autosave period
    autosave_period_s: 60.0
    database_index: kdtree          # kdtree: incremental cKDTree + exact tail; scan: exact matrix-vector search
    queue_size: 5                   # node only: scans waiting for the worker; beyond it the oldest are dropped
    diagnostics_period_s: 1.0       # node only: /diagnostics rate
    sync_wait_s: 0.2                # node only: wait up to this long for the odometry (and image) stamped after a scan
    map_frame: map                  # node only: frame of the stored poses, for ~/relocalization into an earlier session
    preprocessing:
      min_range_m: 0.0
      max_range_m: 80.0             # also the Scan Context radius
      ground_removal: none          # the descriptor keeps the ground (bin = max height)
      voxel_size_m: 0.0
      sampling: none
      normalize: false
      seed: 0
    icp:                            # geometric verification (lpr_core/verify): accept on fitness and inlier RMSE
      voxel_size_m: 0.5             # stored keyframe clouds: one point per voxel
      max_correspondence_m: 1.0
      min_fitness: 0.5
      max_rmse_m: 0.3               # point-to-plane
      min_structure_fitness: 0.35   # share of the query's non-ground points that lie on a match surface
      max_translation_m: 8.0        # a loop is the same place: keyframes at most this far apart
    scan_context:
      num_rings: 20
      num_sectors: 60
      lidar_height_m: 2.0
      num_candidates: 10
