# Scan Context, the training-free baseline (gisbi-kim/scancontext): parameters of loop_closure_node and `lpr replay`.
# Use: loop_closure_node --ros-args --params-file config/scan_context.yaml  (or -p name:=value for one parameter)
/**:
  ros__parameters:
    model: scan_context
    checkpoint: ""
    device: cpu
    distance_threshold: 0.13        # reference SC threshold (typical 0.1-0.2); lower = fewer, surer loops
    exclusion_window_s: 30.0        # only keyframes older than this (message stamps) can match
    top_k: 1                        # loop candidates published per query scan
    keyframe_every_n: 1             # without odometry, every n-th scan becomes a keyframe
    keyframe_distance_m: 0.0        # with odometry: keyframe after this much travel (0: every_n rule)
    keyframe_rotation_deg: 0.0      # ... or this much rotation (0: off)
    min_points: 100                 # scans with fewer valid points are rejected (counted in diagnostics)
    database_path: ""               # load at start, save atomically on shutdown and every autosave period
    autosave_period_s: 60.0
    database_index: kdtree          # kdtree: incremental cKDTree + exact tail; scan: exact matrix-vector search
    queue_size: 5                   # node only: scans waiting for the worker; beyond it the oldest are dropped
    diagnostics_period_s: 1.0       # node only: /diagnostics rate
    preprocessing:
      min_range_m: 0.0
      max_range_m: 80.0             # also the Scan Context radius
      ground_removal: none          # the descriptor keeps the ground (bin = max height)
      voxel_size_m: 0.0
      sampling: none
      normalize: false
      seed: 0
    scan_context:
      num_rings: 20
      num_sectors: 60
      lidar_height_m: 2.0
      num_candidates: 10
