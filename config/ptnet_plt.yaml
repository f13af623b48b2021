# PTNet-PLT (point transformer with pyramid learnable tokens, lpr_core/models/ptnet_plt.py): parameters of
# loop_closure_node and `lpr replay`. Use: loop_closure_node --ros-args --params-file config/ptnet_plt.yaml
# CPU default: the 20,000 raw points all feed the KPConv embedding, whose output lives on 4096 voxel-grid points
# (stages 4096/1024/256/64) so that a scan takes <= 100 ms on a 2-core CPU. The paper's layout (embedding and first
# attention stage on all 20,000 points, FPS down to 4096/1024/256): config/ptnet_plt_paper.yaml.
/**:
  ros__parameters:
    model: ptnet_plt
    checkpoint: ""                  # "": the shipped checkpoint; none: untrained weights; else a .pt file
    device: cpu                     # cpu, cuda, cuda:0, ...
    num_threads: 2                  # torch threads: the model must not starve the SLAM it serves
    distance_threshold: 0.0         # L2 between L2-normalised descriptors, in [0, 2]; 0: the checkpoint's calibrated one
    candidate_threshold: 2.0        # with verification: candidates up to this go to ICP (0: distance_threshold). 2 = any
                                    # (L2 of unit descriptors): on the real hku_mb no distance tells a loop from a false
                                    # match (its false top-1 matches lie nearer than its true ones for every model,
                                    # Scan Context too: lpr eval's separation 0.12-0.40, 0.5 is chance); with the
                                    # calibrated thresholds MPOE-Net and PTNet-PLT found 0 of its 12 revisiting keyframes,
                                    # GCP-Net 4 (previous checkpoint 0), FGF-Net 7 (9 at one view); with 2 each found
                                    # 10: the descriptor ranks the top_k candidates and ICP decides
    exclusion_window_s: 30.0        # only keyframes older than this (message stamps) can match
    top_k: 3                        # descriptor candidates per query scan, verified best first until one is accepted
    yaw_views: 0                    # 0: 2 for a sensor seeing >= 180 deg of azimuth, else 1 (at the first keyframe).
                                    # [C] 2: the descriptor summed over the scan turned 0 and 180 deg: reverse revisits match
                                    # (validation recall@1 0.335 -> 0.68, F1max 0.385 -> 0.615) on world 901; 2 network passes a scan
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
    database_index: scan            # exact matrix-vector search (29x faster than the KD-tree for 256-d keys)
    queue_size: 5                   # node only: scans waiting for the worker; beyond it the oldest are dropped
    diagnostics_period_s: 1.0       # node only: /diagnostics rate
    sync_wait_s: 0.2                # node only: wait up to this long for the odometry stamped after a scan
    preprocessing:                  # [P] raw scans: no ground removal, no voxel grid, metric points
      min_range_m: 0.0
      max_range_m: 80.0             # [C] crop (HDL-64 range)
      ground_removal: none
      voxel_size_m: 0.0
      sampling: random              # [C] a fixed 20,000 points: random drop, or padding by repetition
      num_points: 20000             # = ptnet_plt.input_points
      normalize: false              # the network takes metres
      seed: 0
    icp:                            # geometric verification (lpr_core/verify): accept on fitness and inlier RMSE
      voxel_size_m: 0.5             # stored keyframe clouds: one point per voxel
      max_correspondence_m: 1.0
      min_fitness: 0.5
      max_rmse_m: 0.3               # point-to-plane
      min_structure_fitness: 0.35   # share of the query's non-ground points that lie on a match surface
      max_translation_m: 8.0        # a loop is the same place: keyframes at most this far apart
    ptnet_plt:
      input_points: 20000                     # [P 20k+ raw points; C fixed size]
      descriptor_dim: 256                     # [C] = sum of stage_dims
      stage_points: [4096, 1024, 256, 64]     # [C] stage 1 chosen by a voxel grid, stages 2-4 by FPS (prefixes)
      widths: [32, 64, 128, 256]              # [C] feature width per stage
      heads: [1, 2, 4, 8]                     # [C] self-attention heads per stage
      tokens: [8, 4, 2, 1]                    # [P decreasing to 1; C the counts] learnable tokens per stage
      cube_sizes: [4.0, 12.0, 24.0, 48.0]      # [C] cube edge per stage, metres
      max_cube_points: [64, 64, 64, 64]       # [C] denser cubes split into runs of at most this many (0: never)
      shifted: true                           # [P] second block on cubes shifted by half (false: "w/o shift" ablation)
      position_encoding: true                 # [C] learned offset-from-cube-centre encoding in each block
      ffn_ratio: 2                            # [C] FFN hidden width / width
      embed_neighbors: 16                     # [C] KPConv neighbourhood: k nearest of the 20,000 input points
      kernel_points: 15                       # [P/R KPConv] rigid, linear influence
      kernel_radius_m: 1.5                    # [C] kernel radius (kernel shell at 0.66 of it [R KPConv])
      kernel_sigma_m: 1.0                     # [C] influence distance of a kernel point
      kpconv_normalize: true                  # [R KPConv-PyTorch] divide by the neighbours reaching the kernel
      down_neighbors: 16                      # [C] kNN of the FPS + kNN + max-pool down-sampling
      gumbel_tau: 1.0                         # [R GroupViT] Gumbel-softmax temperature (hard assignment in training)
      stage_dims: [64, 64, 64, 64]            # [C] each stage's tokens projected to this width, concatenated
      stage1_voxel_m: 0.5                     # [C] voxel grid picking the stage-1 points from the 20,000
      fps_candidates: 2048                    # [C] FPS 2048 -> 1024 on a random half of the stage-1 points (0: all)
      sampling_seed: 0                        # [C] seed of to_tensors' random picks (the same scan, the same points)
      intensity_scale: 0.0                    # [C] intensity full scale (1 KITTI, 255 8-bit, 65535 Ouster); 0: auto per scan
      coordinate_scale_m: 80.0                # [C] x, y, z, r divided by this in the input features
      normalize_descriptor: true              # [C] L2-normalised descriptors
