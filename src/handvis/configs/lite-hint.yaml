# The `lite` architecture (MediaPipe joint tokens + self-occlusion geometry + joint-token head) trained
# on real hands: HInt's visibility labels, with presence from HInt's `existence`.
# `handvis train configs/lite-hint.yaml data.root=/path/to/HInt`
base: hint.yaml
name: lite-hint
out: runs/lite-hint
seeds: [0, 1, 2, 3]
ensemble: true   # runs/lite-hint/ensemble: the four seeds' heads averaged, the form `lite` ships in
model:
  backbone: mediapipe_joints
  backbone_weights: null
  head: joint
  hidden_dim: 128
  presence: true
train:
  cache_dtype: float16
