# Training of MMDF for `lpr train --model mmdf` (the architecture and preprocessing: config/mmdf.yaml).
# Simulated drives with camera images only (shipped checkpoints are not trained on KITTI, CC BY-NC-SA); the camera
# costs about 2.5x the ray casting of a scan, so fewer scans per drive than the LiDAR-only models.
model: mmdf
data: ["sim:100:hdl64", "sim:101:vlp16", "sim:102:os128", "sim:103:hdl64", "sim:104:os128", "sim:105:vlp16",
       "sim:106:hdl64", "sim:107:os128", "sim:108:vlp16", "sim:109:hdl64", "sim:110:os128", "sim:111:vlp16"]
                                  # twelve worlds of 300 scans with camera, as MPOE-Net (four before one-drive batches)
validation: ["sim:901:hdl64"]     # held out: another world, never trained on (lpr eval reports on sim:900)
sim: {scans: 300, camera: true, randomize: true}
validation_sim: {scans: 800}      # the whole default tour: three revisits, one driven in reverse
positive_m: 4.0                   # loop-closure protocol (the paper: 5 m / 50 m on KITTI)
negative_m: 20.0
batch_size: 8                     # [P] batch 8
pairs_per_anchor: 1
one_sequence_batches: true        # [C] negatives from the same drive, not other drives (sensor, mount): see mpoe_net.yaml
epochs: 20
steps_per_epoch: 40                # a validation every 40 steps: the checkpoint is the best validated epoch
lr: 0.0005                        # [C] the paper's SGD 5e-6 for 100 epochs does not fit a 60-minute CPU budget
weight_decay: 0.0001
time_budget_min: 60
patience: 2                       # stop two validated epochs after the best
validation_window_s: 10.0
loss: {name: contrastive, margin: 50.0}   # [P] contrastive on unnormalised Euclidean distance, margin 50
augment: {rotation_deg: 0.0, flips: false, translation_sigma: 0.0}   # points must stay where the image sees them
