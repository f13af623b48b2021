# MMDF (multi-modal deep feature, LiDAR + camera): parameters of loop_closure_node and `lpr replay`.
# CPU default: narrower than the paper (see lpr_core/models/mmdf.py); config/mmdf_paper.yaml is the paper's size.
# Use: loop_closure_node --ros-args --params-file config/mmdf.yaml  (the node also subscribes image and camera_info)
/**:
  ros__parameters:
    model: mmdf
    checkpoint: ""                  # "": the shipped checkpoint; none: untrained weights; else a .pt file
    device: cpu
    num_threads: 2                  # torch threads: the model must not starve the SLAM it serves
    distance_threshold: 0.0         # 0: the checkpoint's calibrated threshold (the paper uses 25 on its descriptors)
    candidate_threshold: 0.0           # with verification: candidates up to this go to ICP (0: distance_threshold)
    exclusion_window_s: 30.0        # only keyframes older than this (message stamps) can match
    top_k: 3                        # descriptor candidates per query scan, verified best first until one is accepted
    yaw_views: 1                    # camera model: its points must stay in the camera's view (2 is refused)
    keyframe_every_n: 1             # without odometry, every n-th scan becomes a keyframe
    keyframe_distance_m: 1.0        # with odometry: a keyframe after this much travel ...
    keyframe_rotation_deg: 10.0     # ... or this much rotation
    novelty_threshold: 0.05         # without odometry: a scan this close to the last keyframe (robot standing still) is skipped
    min_points: 100                 # scans with fewer valid points are rejected (counted in diagnostics)
    odometry_drift: 0.05            # with odometry: a loop may move a keyframe this fraction of the distance driven ...
    odometry_slack_m: 5.0           # ... plus this from where odometry puts it (odometry_drift 0: no check)
    loop_consistency: 0             # without odometry, N > 0: a verified loop is published only when one of the N keyframes
                                    # before also had one, to a match within N keyframes (hku_mb, no odometry, 2: FGF-Net
                                    # at 1 view 29 true / 13 false -> 28 / 5, Scan Context 8 / 7 -> 6 / 5); 0: off
    lidar_extrinsic: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # LiDAR pose in the odometry's child frame: x y z roll pitch yaw
    verification: icp               # icp: verify candidates geometrically; none: descriptor only
    max_loop_rate_hz: 1.0           # at most this many published loops per second of message time (0: no limit)
    database_path: ""               # load at start, save atomically on shutdown and every autosave period
    autosave_period_s: 60.0
    database_index: scan            # exact matrix-vector search (29x faster than the KD-tree for 128-d keys and more)
    queue_size: 5                   # node only: scans waiting for the worker; beyond it the oldest are dropped
    diagnostics_period_s: 1.0       # node only: /diagnostics rate
    sync_wait_s: 0.2                # node only: wait up to this long for the odometry (and image) stamped after a scan
    camera_slop_s: 0.05             # a scan pairs with the image nearest in stamp within this
    # the camera's pose in the LiDAR frame (x y z roll pitch yaw) or KITTI's 12-number Tr_velo_to_cam; this default
    # is the simulator's KITTI-like camera (lpr sim writes it into OUT_DIR/params.yaml): set your own
    camera_extrinsic: [0.0, -1.0, 0.0, -0.004, 0.0, 0.0, -1.0, -0.076, 1.0, 0.0, 0.0, -0.272]
    preprocessing:                  # the paper: points outside the image removed, then 5000 random points
      min_range_m: 0.0              # the front camera does not see the vehicle itself
      max_range_m: 80.0             # HDL-64 range on KITTI; also the normalisation radius
      ground_removal: none          # the paper removes no ground: the road is part of what the camera sees
      voxel_size_m: 0.0             # [P] random points of the raw scan, no voxel grid
      sampling: random
      num_points: 5000
      crop_to_camera: true
      normalize: true               # PointNetVLAD's input convention (MMDF fine-tunes from PointNetVLAD); pixels use metres
      seed: 0
    icp:                            # geometric verification (lpr_core/verify): accept on fitness and inlier RMSE
      voxel_size_m: 0.5             # stored keyframe clouds: one point per voxel
      max_correspondence_m: 1.0
      min_fitness: 0.5
      max_rmse_m: 0.3               # point-to-plane
      min_structure_fitness: 0.35   # share of the query's non-ground points that lie on a match surface
      max_translation_m: 8.0        # a loop is the same place: keyframes at most this far apart
    mmdf:
      input_points: 5000            # [P]
      descriptor_dim: 128           # [P]
      image_height: 96              # [C] input image; camera images of another size are resized (paper: 640 x 192)
      image_width: 320              # [C]
      point_widths: [32, 64, 128, 256]  # [C] PointNet stages, fused at each width (paper 64, 128, 256, 512)
      image_widths: [16, 32, 64, 128]   # [C] 3x3 conv + BN + ReLU blocks at constant resolution (paper 64 ... 512)
      input_transform: true         # [P] PointNet input transform
      transform_widths: [64, 128, 256]  # [C] T-Net MLP (PointNet 64, 128, 1024)
      transform_fc: [128, 64]       # [C] T-Net FC (PointNet 512, 256)
      clusters: 32                  # [C] NetVLAD clusters (paper 64)
      fc_rank: 0                    # [C] 0: full NetVLAD FC; > 0: low-rank FC
      gating: true                  # [R] context gating (PointNetVLAD)
