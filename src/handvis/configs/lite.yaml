# The embedded default model ("lite"): MediaPipe's hand-landmark network (pretrained on real hands,
# shipped in the package), frozen, read out as one token per joint (local features at the predicted
# joint + self-occlusion geometry ray cast through a hand volume on its 3D landmarks), and a small
# joint-token head with the GAU across joints, with a presence output.
# Trained on both landmark sources: every training hand once on the landmark network's own joints
# (what a user's image gives) and once on the render's true 3D joints plus noise the size of the
# network's error on real hands (median 0.12-0.28 of the wrist-to-middle-knuckle length there), so
# that the head learns to read the geometry, which on the renders' own landmarks (median error
# 0.45) it could not.
# Data (32,257 training hands, 62 % of them in the photo look: the 3,750 of the first render, 3,507
# and 5,000 plain ones from two more seeds, 2 x 6,000 in the photo look, and 8,000 in the photo look with
# objects in front of every hand (--occluders all: twice the object-occluded joints of the other renders);
# VAL/TEST are the first render's):
#   handvis synth --out data/synth --n 5000 --seed 0 --val-frac 0.1 --test-frac 0.15
#   handvis synth --out data/synth --n 3507 --seed 7 --val-frac 0 --test-frac 0 --name new    (TRAIN_new_img)
#   handvis synth --out data/synth --n 5000 --seed 11 --val-frac 0 --test-frac 0 --name more  (TRAIN_more_img)
#   handvis synth --out data/synth --n 6000 --seed 31 --val-frac 0 --test-frac 0 --look photo --name photo   (TRAIN_photo_img)
#   handvis synth --out data/synth --n 6000 --seed 37 --val-frac 0 --test-frac 0 --look photo --name photob  (TRAIN_photob_img)
#   handvis synth --out data/synth --n 8000 --seed 41 --val-frac 0 --test-frac 0 --look photo --occluders all --name occl  (TRAIN_occl_img)
# Train: `handvis train lite`  (then `handvis evaluate runs/lite/ensemble --root data/synth --subsets TEST_synth_img`)
name: lite
out: runs/lite
seeds: [0, 1, 2, 3]
ensemble: true   # then runs/lite/ensemble: the four seeds' heads, logits averaged (what is shipped)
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
  train_subsets: [TRAIN_synth_img, TRAIN_new_img, TRAIN_more_img, TRAIN_photo_img, TRAIN_photob_img, TRAIN_occl_img]
  val_subsets: [VAL_synth_img]
  test_subsets: [TEST_synth_img]
  min_bbox_side: 20
  augment: hint
  augment_copies: 0
  num_workers: 0
  landmarks: both
  landmark_noise: [0.15, 0.3]
train:
  epochs: 60
  batch_size: 256
  lr: 0.001
  weight_decay: 0.05
  warmup_epochs: 3
  grad_clip: 1.0
  cache: true
  cache_dtype: float16
