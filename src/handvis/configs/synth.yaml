# The embedded model: MediaPipe's hand-landmark network (pretrained on real hands, shipped in the
# package) as a frozen lite backbone + the published GAU head, with a second "presence" output.
# Data: `handvis synth --out data/synth --n 5000 --seed 0 --val-frac 0.1 --test-frac 0.15`
# Train: `handvis train configs/synth.yaml`  (then `handvis evaluate runs/synth/seed0 --root data/synth ...`)
name: synth
out: runs/synth
seeds: [0]
model:
  backbone: mediapipe_hand
  backbone_weights: null
  head: gau
  hidden_dim: 256
  dropout: 0.1
  presence: true
  freeze_backbone: true
data:
  kind: hint
  root: data/synth
  train_subsets: [TRAIN_synth_img]
  val_subsets: [VAL_synth_img]
  test_subsets: [TEST_synth_img]
  min_bbox_side: 20
  augment: hint
  augment_copies: 2
  num_workers: 2
train:
  epochs: 100
  batch_size: 256
  lr: 0.001
  weight_decay: 0.05
  warmup_epochs: 3
  grad_clip: 1.0
  cache: true
  cache_dtype: float16
