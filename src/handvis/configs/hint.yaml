# The paper's recipe on HInt: frozen WiLoR ViT-H + GAU head, 3 seeds.
# Differences from the published code: selection on VAL_* (not TEST_*), VAL_* not merged into training.
name: hint-wilor-gau
out: runs/hint-wilor-gau
seeds: [0, 1, 2]
model:
  backbone: wilor
  backbone_weights: wilor_final.ckpt
  head: gau
  hidden_dim: 256
  dropout: 0.1
  freeze_backbone: true
data:
  kind: hint
  root: data/HInt          # override with data.root=/path/to/HInt
  train_subsets: [TRAIN_ego4d_img, TRAIN_epick_img, TRAIN_newdays_img]
  val_subsets: [VAL_ego4d_img, VAL_epick_img, VAL_newdays_img]
  test_subsets: [TEST_ego4d_img, TEST_epick_img, TEST_newdays_img]
  min_bbox_side: 20
  augment: hint
  augment_copies: 4        # augmented feature copies per sample; each epoch samples one (0 = clean only)
train:
  epochs: 100
  batch_size: 256
  lr: 0.001
  weight_decay: 0.05
  warmup_epochs: 3
  grad_clip: 1.0
  amp: true
  cache: true
  cache_dtype: bfloat16
