# GCP-Net (graph convolution with pooling, lpr_core/models/gcp_net.py): parameters of loop_closure_node and `lpr replay`.
# Use: loop_closure_node --ros-args --params-file config/gcp_net.yaml  (or -p name:=value for one parameter)
# CPU default: the paper's backbone with a smaller NetVLAD head (16 clusters x 512-d, 2.53M parameters, a 9.7 MiB checkpoint);
# the paper-size head (64 clusters x 1024-d, 17.6M parameters, 70 MB) is config/gcp_net_paper.yaml.
/**:
  ros__parameters:
    model: gcp_net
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
                                    # (validation recall@1 0.48 -> 0.605, F1max 0.358 -> 0.496) on world 901; 2 network passes a scan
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
      num_points: 4096              # = gcp_net.input_points
      normalize: true
      seed: 0
    gcp_net:
      input_points: 4096            # [P]
      neighbors: 20                 # [P] kNN graph of each graph convolution (self excluded)
      supports: 1                   # [P] support number of each 3D-GCN kernel
      surface_channels: 32          # [R SBDD-Net] 4096 points
      conv1_channels: 64            # [R] 4096 points
      conv2_channels: 128           # [R] 1024 points
      conv3_channels: 256           # [R] 1024 points
      conv4_channels: 512           # [C] 256 points; 1024 in the reference (paper file)
      pool_rate: 4                  # [R 3dgcn] graph max-pool keeps 1/4 of the points
      pool_neighbors: 4             # [R 3dgcn] max over the 4 nearest other points
      pool_order: fps               # [C] eval-mode pooling keeps prefixes of an FPS order, or of a coordinate hash (random-like)
      train_pooling: random         # [P] training pools random subsets (the paper); prefix: the eval-mode prefixes too
      clusters: 16                  # [C] NetVLAD clusters; 64 [P] in the paper file
      fc_rank: 0                    # [C] 0: full NetVLAD FC; r > 0: low-rank FC through r
      gating: true                  # [P/R] context gating after the NetVLAD FC
      descriptor_dim: 256           # [C] 1024 in the reference code
