# Training of GCP-Net for `lpr train --model gcp_net` (the architecture and preprocessing: config/gcp_net.yaml).
# Simulated drives only (the shipped checkpoint must not be trained on KITTI/MulRan, CC BY-NC-SA): three sensors,
# randomised mounts, noise, intensity scales, parked cars, vegetation and traffic, so it cannot learn the simulator.
model: gcp_net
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
                                  # sensor, so that positive pairs span two sensors (as fgf_net.yaml). The previous
                                  # checkpoint's run (9926b08): the first 24 of these, 40-step epochs validated at two
                                  # views, kept epoch 5 of 7 (200 steps). This config's run: doc/training_history.md
validation: ["sim:901:hdl64", "sim:904:os128:loop"]   # held out: two worlds and two sensors, never trained on
sim: {scans: 300, camera: false, randomize: true}
validation_sim: {scans: 800}      # the whole default tour: three revisits, one driven in reverse
positive_m: 4.0                   # loop-closure protocol: same place within 3-5 m ...
negative_m: 20.0                  # ... different beyond 20 m
batch_size: 16
pairs_per_anchor: 1
one_sequence_batches: true        # [C] negatives from the same drive, not other drives (sensor, mount): see mpoe_net.yaml
epochs: 20
steps_per_epoch: 100               # a validation every 100 steps
lr: 0.0003                        # [C] the paper's 5e-6 suits its 20-epoch Oxford schedule, not a 60-minute CPU budget; 1e-3 (45 min) lost to the untrained net on real scans
weight_decay: 0.0001
time_budget_min: 60
patience: 3                       # stop three validated epochs after the best
validation_window_s: 10.0
validation_yaw_views: 1           # validate each epoch at one view; the kept checkpoint is calibrated at two once, at the end
loss: {name: lazy_quadruplet, margin: 0.5, second_margin: 0.2}   # [P] alpha 0.5, beta 0.2
augment: {rotation_deg: 180.0}    # full yaw: reverse revisits
