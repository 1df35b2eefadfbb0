# A CPU real-time model on real data: the MediaPipe lite backbone + GAU head trained on HInt.
# `handvis train configs/lite-hint.yaml data.root=/path/to/HInt`
base: hint.yaml
name: lite-hint
out: runs/lite-hint
model:
  backbone: mediapipe_hand
  backbone_weights: null
  presence: true
train:
  cache_dtype: float16
