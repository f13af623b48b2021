# MPOE-Net (multi-scale point octree encoding, lpr_core/models/mpoe_net.py): parameters of loop_closure_node and
# `lpr replay`. Use: loop_closure_node --ros-args --params-file config/mpoe_net.yaml  (or -p name:=value)
# CPU default, for ~100 ms a scan end to end on a 2-core CPU and a <= 10 MB checkpoint: the paper's network with half
# the points per stage (FPS 1024/512/256/128, the paper's radii), octant neighbours taken within each stage's own FPS
# sample, and small multi-NetVLAD heads (16 clusters over 64-d features per scale, 32-d each): 2.53M parameters,
# a 9.7 MiB checkpoint. The paper's stages with full heads (18.9M parameters, 72 MiB): config/mpoe_net_paper.yaml.
/**:
  ros__parameters:
    model: mpoe_net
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
                                    # [C] 2: the descriptor summed over the scan turned 0 and 180 deg: reverse revisits match
                                    # (validation recall@1 0.565 -> 0.595, F1max 0.349 -> 0.390) on world 901; 2 network passes a scan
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
      num_points: 4096              # = mpoe_net.input_points
      normalize: true
      seed: 0
    mpoe_net:
      input_points: 4096                      # [P]
      stage_points: [1024, 512, 256, 128]     # [C] half the paper's 2048/1024/512/256 (CPU time); FPS prefixes
      radii: [0.1, 0.1, 0.25, 0.5]            # [P] octant search radius per stage (normalised units)
      widths: [64, 128, 256, 512]             # [C] C_i, each stage's output width
      branch_widths: [64, 64, 128, 256]       # [R SOE-Net pointSIFT out_channel] width of the (1,2) convs
      share_branches: false                   # [C] separate conv stacks for the nearest and the farthest branch
      search_ref: sampled                     # [C] octant neighbours among the stage's own FPS sample (stage 1 sees
                                              # its 1024 points; "previous": all 4096, +~25 ms a scan on this CPU)
      attention_groups: 8                     # [P] G of the grouped offset attention
      attention: [true, true, true, true]     # [P] grouped offset attention after each stage
      fp_widths: [64, 64, 64, 64]             # [C] width of F'_1..F'_4 (F'_4 = MLP(F_4)); NetVLAD input width
      clusters: [16, 16, 16, 16]              # [C] NetVLAD clusters per scale (64 [R SOE-Net] in the paper file)
      vlad_dims: [32, 32, 32, 32]             # [C] each scale's NetVLAD output (full FC 16*64 -> 32)
      fc_rank: 0                              # [C] 0: full NetVLAD FCs; r > 0: low-rank FCs through r
      descriptor_dim: 256                     # [P]
      head_bn_eps: 1.0e-5                     # [C] eps of the BatchNorm after the FC (1e-12: it standardises
                                              # the FC outputs, whose variance starts near 5e-11)
