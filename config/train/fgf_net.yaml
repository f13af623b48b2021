# Training of FGF-Net for `lpr train --model fgf_net` (the architecture and preprocessing: config/fgf_net.yaml).
# Simulated drives only (the shipped checkpoint must not be trained on KITTI/MulRan, CC BY-NC-SA): three sensors,
# randomised mounts, noise, intensity scales, parked cars, vegetation and traffic, so it cannot learn the simulator.
model: fgf_net
data: ["sim:100:hdl64", "sim:101:vlp16", "sim:102:os128", "sim:103:hdl64", "sim:104:os128", "sim:105:vlp16",
       "sim:106:hdl64", "sim:107:os128", "sim:108:vlp16", "sim:109:hdl64", "sim:110:os128", "sim:111:vlp16",
       "sim:112:hdl64:loop", "sim:113:vlp16:figure8", "sim:114:os128:loop", "sim:115:hdl64:figure8",
       "sim:116:vlp16:loop", "sim:117:os128:figure8", "sim:118:hdl64:reverse", "sim:119:os128:reverse",
       "sim:120:hdl64:kitti:../shared/data/real/kitti_odometry/sequences/00/poses.txt", "sim:121:vlp16:kitti:../shared/data/real/kitti_odometry/sequences/02/poses.txt",
       "sim:122:os128:kitti:../shared/data/real/kitti_odometry/sequences/05/poses.txt", "sim:123:hdl64:kitti:../shared/data/real/kitti_odometry/sequences/06/poses.txt",
       "sim:100:vlp16@1700001000", "sim:101:os128@1700001000", "sim:102:hdl64@1700001000", "sim:103:vlp16@1700001000", "sim:104:hdl64@1700001000", "sim:105:os128@1700001000",
       "sim:106:vlp16@1700001000", "sim:107:hdl64@1700001000", "sim:108:os128@1700001000", "sim:109:vlp16@1700001000", "sim:110:hdl64@1700001000", "sim:111:os128@1700001000"]
                                  # 36 drives of 300 scans: tours, loops, figure-eights, out-and-back, KITTI paths
                                  # (08's is held out for lpr eval), and a second session of each tour world by another
                                  # sensor, so that positive pairs span two sensors (the 24 drives before gave none: the
                                  # previous checkpoint's cross-sensor AR@1 was 0.226, README "Across sensors")
validation: ["sim:901:hdl64", "sim:904:os128:loop"]   # held out: two worlds and two sensors, never trained on
sim: {scans: 300, camera: false, randomize: true}
validation_sim: {scans: 800}      # the whole default tour: three revisits, one driven in reverse
positive_m: 4.0                   # loop-closure protocol: same place within 3-5 m ...
negative_m: 20.0                  # ... different beyond 20 m
batch_size: 16
pairs_per_anchor: 3                # four views of each place per batch: Smooth-AP ranks several positives
one_sequence_batches: true        # [C] negatives from the same drive, not other drives (sensor, mount): see mpoe_net.yaml
epochs: 20                        # the cosine schedule's length too; annealed over the 8 the budget reaches
                                  # instead, it validated higher in epochs 3-6 but not at the end (README)
steps_per_epoch: 60                # a checkpoint and a validation every 60 steps
                                   # Tried (commit 0fa0eab): 4 epochs of 110 steps, so that the cosine rate anneals within
                                   # the budget. Validated at the node's two views (901 + 904: 270-360 s an epoch), and
                                   # its steps slowed from 5.0 to 8.1 s, not traced. So the budget cut epoch 4 and it kept
                                   # epoch 3 (330 steps): 0.877 / 0.862, below the shipped checkpoint's 0.907 / 0.892
                                   # at two views. Not shipped.
                                   # Re-run of this config (4db4ee7, validation at one view): 517 steps in the budget,
                                   # kept epoch 7 (420 steps): 0.866 / 0.835, at two views 0.883 / 0.856; the shipped
                                   # checkpoint's 0.884 / 0.874 and 0.907 / 0.892 stay. No step slowdown (steps.csv).
lr: 0.001                         # [R] MinkLoc3Dv2: Adam 1e-3, weight decay 1e-4
weight_decay: 0.0001
time_budget_min: 60
patience: 3                       # stop three validated epochs after the best
validation_window_s: 10.0
validation_yaw_views: 1           # validate each epoch at one view, as the shipped run did (config/fgf_net.yaml had
                                  # yaw_views 1 then); the kept checkpoint is then calibrated for the node's two views
                                  # once, at the end: a two-view validation every epoch cost 270-360 s (0fa0eab's run)
loss: {name: truncated_smooth_ap, tau: 0.01, positives_per_query: 4}   # [P, R MinkLoc3Dv2]
augment: {rotation_deg: 180.0}    # full yaw: reverse revisits
