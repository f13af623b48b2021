# Training of MPOE-Net for `lpr train --model mpoe_net` (the architecture and preprocessing: config/mpoe_net.yaml).
# Simulated drives only (the shipped checkpoint must not be trained on KITTI/MulRan, CC BY-NC-SA): three sensors,
# randomised mounts, noise, intensity scales, parked cars, vegetation and traffic, so it cannot learn the simulator.
model: mpoe_net
data: ["sim:100:hdl64", "sim:101:vlp16", "sim:102:os128", "sim:103:hdl64", "sim:104:os128", "sim:105:vlp16",
       "sim:106:hdl64", "sim:107:os128", "sim:108:vlp16", "sim:109:hdl64", "sim:110:os128", "sim:111:vlp16"]
                                  # twelve worlds of 300 scans: on four of 500, validation peaked after 40 steps
                                  # Tried: frozen BatchNorm statistics estimated on 16 training batches (a9707ad,
                                  # reverted): validation from 0.180 / 0.110 (untrained 0.435 / 0.364), collapsed
                                  # to loss 0.700 at lr 5e-4 and 1e-4 (README, Training and evaluation).
                                  # Tried: no rotation or flips: loss 0.696, validation 0.410 / 0.256, 0.400 / 0.266
                                  # in epochs 1-2 (untrained 0.435 / 0.364 at one view). Not the fix either.
                                  # Tried: FGF-Net's 24 drives, validated on 901 + 904 at one view: untrained 0.642 /
                                  # 0.632, best epoch (1) 0.533 / 0.453, then falling; loss stuck at 0.700 (the margins'
                                  # sum: positive and negative distances equal). Not shipped.
validation: ["sim:901:hdl64"]     # held out: another world, never trained on (lpr eval reports on sim:900)
sim: {scans: 300, camera: false, randomize: true}
validation_sim: {scans: 800}      # the whole default tour: three revisits, one driven in reverse
positive_m: 4.0                   # loop-closure protocol: same place within 3-5 m ...
negative_m: 20.0                  # ... different beyond 20 m
batch_size: 16
pairs_per_anchor: 1
one_sequence_batches: true        # [C] negatives from the same drive: with anchors from all twelve drives the easy
                                  # negatives were other drives (sensor, mount), and validation fell from epoch 1
epochs: 40
steps_per_epoch: 40                # a validation every 40 steps: the checkpoint is the best validated epoch
lr: 0.0005                        # [C] 5e-4: its collapsed start (distances ~1e-4) spread too slowly at the paper's 1e-4 [P]. Adam 1e-4 (the paper halves it every 5 of 30 epochs); at 3e-4 validation recall@1 fell from 0.43 (untrained) to 0.09 in two epochs
weight_decay: 0.0001
time_budget_min: 30
patience: 4                       # stop four validated epochs after the best
validation_window_s: 10.0
loss: {name: hard_quadruplet, margin: 0.5, second_margin: 0.2}   # [P] SOE-Net margin 0.5; second [C]. With mixed batches and BatchNorm in training mode, four runs (lr 3e-4 and 1e-4, yaw 180 and 30 degrees, this loss and the lazy quadruplet) left positives as far apart as negatives (1.36-1.37 vs 1.46) and validation recall@1 at 0.09-0.19 (untrained 0.43)
augment: {rotation_deg: 180.0}    # full yaw: reverse revisits
freeze_batchnorm: true            # [C] untrained, in training mode, its batch statistics put two scans 2 m apart as far
                                  # apart as two places (1.40 vs 1.45; GCP-Net 0.88 vs 1.46); in eval mode 1e-4 vs 2e-4.
                                  # Frozen, training separates them (0.016 vs 0.098 after 120 steps), but validation
                                  # peaked in epoch 1 (recall@1 0.46, F1max 0.31; untrained 0.43, 0.36) and fell after
                                  # Tried: training_batchnorm: [bn] (the BatchNorm after the FC on batch statistics) with
                                  # validation_yaw_views: 1: loss 0.79 -> 0.41-0.52, kept epoch 5 of 8 (30-min budget):
                                  # 0.555 / 0.400 at one view, 0.580 / 0.430 at two (shipped: 0.565 / 0.349, 0.595 /
                                  # 0.390); held out no better (tour 0.545 / 0.580 vs 0.547 / 0.611; README). Not shipped
                                  # Tried: that, on gcp_net.yaml's 36 drives and two validation worlds, 50-step epochs:
                                  # untrained 0.640 / 0.631; best 0.677 / 0.569 (lr 5e-4), 0.665 / 0.568 (lr 1e-4), the
                                  # distances shrinking (doc/training_history.md). Not shipped
                                  # Tried: that with head_bn_eps 1e-12 and batchnorm_estimate_batches: 16 (its running
                                  # variance had kept 0.9^steps of 1): 0.592 / 0.538, 0.568 / 0.498. Not shipped
