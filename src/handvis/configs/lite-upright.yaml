# `lite`'s recipe on the upright crop: the backbone `mediapipe_joints_upright` finds the hand's
# orientation in a first pass of MediaPipe's network and reads the tokens from the crop rotated so
# that the hand points up (MediaPipe trained its network on such crops; on the renders its landmarks
# are about half as far off there). Two passes per hand, so twice `lite`'s cost.
# Measured before this config was trained in full (docs/model_card_lite.md, "An upright crop"): heads
# trained on 10,200 of these renders reach validation mAP 0.907 / within-hand 0.827 on upright crops,
# against 0.883 / 0.800 for the same recipe on `lite`'s crop (2 seeds each).
# Seed 0 of this config, trained in full: test mAP 0.928, within-hand 0.862 (`lite`'s four heads: 0.917, 0.852).
# `handvis train lite-upright data.root=data/synth` (the renders of configs/lite.yaml)
base: lite.yaml
name: lite-upright
out: runs/lite-upright
model:
  backbone: mediapipe_joints_upright
