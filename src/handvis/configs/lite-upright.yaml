# `lite`'s recipe on the upright crop: the backbone `mediapipe_joints_upright` finds the hand's
# orientation in a first pass of MediaPipe's network and reads the tokens from the crop rotated so
# that the hand points up (MediaPipe trained its network on such crops; on the renders its landmarks
# are about half as far off there). Two passes per hand: 2.3-2.5x `lite`'s time on an idle core (53 against 21-24 ms).
# Measured before this config was trained in full (docs/model_card_lite.md, "An upright crop"): heads
# trained on 10,200 of these renders reach validation mAP 0.907 / within-hand 0.827 on upright crops,
# against 0.883 / 0.800 for the same recipe on `lite`'s crop (2 seeds each).
# Trained in full (4 seeds): test mAP 0.935, within-hand 0.876 (`lite`: 0.917, 0.852); on the real labelled
# hands lower than `lite` (0.670 / 0.57 / 0.423 against 0.821 / 0.65 / 0.646), on the footage level: not shipped.
# backbone_kwargs: {upright_min_flag: 0.5} turns only crops where the first pass finds a hand.
# `handvis train lite-upright data.root=data/synth` (the renders of configs/lite.yaml)
base: lite.yaml
name: lite-upright
out: runs/lite-upright
model:
  backbone: mediapipe_joints_upright
