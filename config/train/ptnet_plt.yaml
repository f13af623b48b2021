# Training of PTNet-PLT for `lpr train --model ptnet_plt` (the architecture and preprocessing: config/ptnet_plt.yaml).
# Simulated drives only (the shipped checkpoint must not be trained on KITTI/MulRan, CC BY-NC-SA): three sensors,
# randomised mounts, noise, intensity scales, parked cars, vegetation and traffic, so it cannot learn the simulator.
model: ptnet_plt
data: ["sim:100:hdl64", "sim:101:vlp16", "sim:102:os128", "sim:103:hdl64"]
                                  # four worlds of 500 with mixed batches: the shipped run. Twelve worlds of 300 with
                                  # one-drive batches (as the other three; commit 3c08ee6) validated at 0.56 / 0.47
                                  # (recall@1 / F1max at yaw_views 2, epoch 2 of 6 with patience 4), below this
                                  # checkpoint's 0.68 / 0.615 at two views: not shipped. FGF-Net's 24 drives of 300 in
                                  # mixed batches, validated on 901 + 904 with patience 3 (63518db, 280 steps, 43.5 min),
                                  # peaked at epoch 4 with 0.827 / 0.741, below this checkpoint's 0.835 / 0.799 there
                                  # (lpr calibrate --yaw-views 2 on those two worlds): not shipped either
validation: ["sim:901:hdl64"]     # held out: another world, never trained on (lpr eval reports on sim:900)
sim: {scans: 500, camera: false, randomize: true}
validation_sim: {scans: 800}      # the whole default tour: three revisits, one driven in reverse
positive_m: 4.0                   # loop-closure protocol: same place within 3-5 m ...
negative_m: 20.0                  # ... different beyond 20 m
batch_size: 16
pairs_per_anchor: 1
epochs: 20
steps_per_epoch: 40                # a validation every 40 steps: the checkpoint is the best validated epoch
lr: 0.0003                        # [C] the paper gives none
weight_decay: 0.0001
time_budget_min: 60
patience: 2                       # stop two validated epochs after the best (the shipped run was stopped by hand so)
validation_window_s: 10.0
loss: {name: triplet, margin: 0.2}   # [P] triplet margin loss; margin [C]
augment: {rotation_deg: 180.0, unit: 50.0}   # full yaw; metric points: jitter and translation in units of 50 m
