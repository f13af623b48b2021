# FGF-Net (frequency-guided fusion of voxel and point features, lpr_core/models/fgf_net.py): parameters of
# loop_closure_node and `lpr replay`.
# Use: loop_closure_node --ros-args --params-file config/fgf_net.yaml  (or -p name:=value for one parameter)
# The paper's configuration (0.21M parameters; paper: 0.22M); ablation "A" of the paper: -p fgf_net.fusion:=sum.
/**:
  ros__parameters:
    model: fgf_net
    checkpoint: ""                  # "": the shipped checkpoint; none: untrained weights; else a .pt file
    device: cpu                     # cpu, cuda, cuda:0, ...
    num_threads: 2                  # torch threads: never starve the SLAM it serves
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
                                    # 2: the descriptor summed over the scan turned 0 and 180 deg (reverse revisits), 2 passes:
                                    # on validation worlds 901 + 904 recall@1 / F1max 0.907 / 0.892 vs 0.884 / 0.874 at 1.
                                    # A narrow field of view (Livox Avia, 70 deg) turned 180 deg sees another scene: 1
                                    # there (hku_mb without odometry: 29 true / 23 false loops at 2, 29 / 13 at 1)
    keyframe_every_n: 1             # without odometry, every n-th scan becomes a keyframe
    keyframe_distance_m: 1.0        # with odometry: a keyframe after this much travel (LIO-SAM, hdl_graph_slam: 1-2 m) ...
    keyframe_rotation_deg: 10.0     # ... or this much rotation
    min_points: 100                 # scans with fewer valid points are rejected (counted in diagnostics)
    odometry_drift: 0.05            # with odometry: a loop may move a keyframe this fraction of the distance driven ...
    odometry_slack_m: 5.0           # ... plus this from where odometry puts it (odometry_drift 0: no check)
    loop_consistency: 0             # without odometry, N > 0: a verified loop is published only when one of the N keyframes
                                    # before also had one, to a match within N keyframes (hku_mb, no odometry, 2: FGF-Net
                                    # at 1 view 29 true / 13 false -> 28 / 5, Scan Context 8 / 7 -> 6 / 5); 0: off
    database_path: ""               # load at start, save atomically on shutdown and every autosave period
    autosave_period_s: 60.0
    database_index: scan            # exact matrix-vector search (29x faster than the KD-tree for 256-d keys)
    queue_size: 5                   # node only: scans waiting for the worker; beyond it the oldest are dropped
    diagnostics_period_s: 1.0       # node only: /diagnostics rate
    preprocessing:                  # shared by fgf_net, gcp_net and mpoe_net (one training cache)
      min_range_m: 1.0
      max_range_m: 50.0             # crop, and the scale into [-1, 1]
      ground_removal: ransac
      ground_distance_m: 0.25
      voxel_size_m: 0.25
      sampling: random
      num_points: 4096              # = fgf_net.input_points
      normalize: true
      seed: 0
    fgf_net:
      input_points: 4096            # [P] points per scan
      descriptor_dim: 256           # [P]
      quantization_step: 0.01       # [P] voxel edge in normalised units (0.5 m at max_range_m 50)
      voxel_channels: [16, 32, 64]  # [C] sparse conv widths, sized to land near the paper's 0.22M parameters
      voxel_kernels: [5, 3, 3]      # [C, R MinkLoc3D/PTC-Net conv0 kernel 5]
      voxel_strides: [1, 2, 2]      # [C]
      stage_points: [1024, 256]     # [P 1024, R PTC-Net 256] prefixes of one FPS order
      stage_voxel_levels: [1, 2]    # [C] the sparse conv whose output each stage's FTU interpolates (0-based)
      stage_channels: [64, 64]      # [C] point-branch width per stage
      k_neighbors: 32               # [P] kNN graph of both stages
      edge_negative_slope: 0.2      # [R DGCNN] EdgeConv LeakyReLU
      fusion: fgfm                  # [P] fgfm (eq. 1-9) | sum (ablation "A": F_p + F_v)
      low_frequency_bands: 16       # [P] |L| = |H| = 16 of the K = 32 DCT coefficients
      band_aggregation: mean        # [C] Agg along the band (eq. 6, 8): mean | sum
      interpolation_k: 3            # [R PTC-Net FTU] voxel centres interpolated per point
      attention_heads: 4            # [C] efficient attention heads
      ffn_ratio: 2                  # [C] transformer FFN hidden width / stage width
      head_hidden: []               # [C] hidden widths of the final MLP ([]: one layer to descriptor_dim)
      gem_p: 3.0                    # [P/R MinkLoc3D] GeM exponent at init
      learn_gem_p: true             # [R MinkLoc3D]
      normalize_descriptor: true    # [C] L2-normalised descriptors
