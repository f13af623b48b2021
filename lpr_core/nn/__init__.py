"""Torch building blocks that the learned models share (pure PyTorch, CPU and CUDA; scipy's cKDTree for big CPU
neighbour searches, open3d's C++ FPS for inference sampling). Import what you need from its module; nothing is
imported here, so a model pays only for the blocks it uses.

Conventions: xyz (B, N, 3); features channels-first (B, C, N) or (B, C, M, K); neighbour indices (B, M, K) int64,
nearest first.

Shared blocks:
- sampling: fps_order, fps_permutation, fps_reorder (numpy, inference), farthest_point_sample (batched torch),
  random_sample.
- neighbors: knn, knn_search, ball_query, octant_search, index_points, gather_features.
- pooling: GeM, ContextGating, NetVLAD.
- propagation: three_nn_interpolate, FeaturePropagation.
- dct: dct_matrix, dct_ii.
- mlp: SharedMLP.

Model-specific blocks (one file each, owned by that model): sparse_conv, edgeconv, attention (FGF-Net);
offset_attention (MPOE-Net); graph_conv (GCP-Net); kpconv, cube_attention (PTNet-PLT); fusion (MMDF).
"""
