# The embedded default model ("lite"): MediaPipe's hand-landmark network (pretrained on real hands,
# shipped in the package), frozen, read out as one token per joint (local features at the predicted
# joint + self-occlusion geometry ray cast through a hand volume on its 3D landmarks), and a small
# joint-token head with the GAU across joints, with a presence output.
# Data (7,257 training hands: the 3,750 of the first render + 3,507 from a second seed; its VAL/TEST as before):
#   handvis synth --out data/synth --n 5000 --seed 0 --val-frac 0.1 --test-frac 0.15
#   handvis synth --out data/synth --n 3507 --seed 7 --val-frac 0 --test-frac 0 --name new   (TRAIN_new_img)
# (on 3,750 hands alone, `data.train_subsets=[TRAIN_synth_img]`, the test mAP was 0.837 instead of 0.861)
# Train: `handvis train lite`  (then `handvis evaluate runs/lite/seed0 --root data/synth --subsets TEST_synth_img`)
name: lite
out: runs/lite
seeds: [0]
model:
  backbone: mediapipe_joints
  backbone_weights: null
  head: joint
  hidden_dim: 128
  dropout: 0.1
  presence: true
  freeze_backbone: true
data:
  kind: hint
  root: data/synth
  train_subsets: [TRAIN_synth_img, TRAIN_new_img]
  val_subsets: [VAL_synth_img]
  test_subsets: [TEST_synth_img]
  min_bbox_side: 20
  augment: hint
  augment_copies: 0
  num_workers: 0
train:
  epochs: 60
  batch_size: 256
  lr: 0.001
  weight_decay: 0.05
  warmup_epochs: 3
  grad_clip: 1.0
  cache: true
  cache_dtype: float16
