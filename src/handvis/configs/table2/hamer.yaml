# Table 2, backbone ablation: hamer (frozen) + GAU head.
base: ../hint.yaml
name: t2-hamer
out: runs/t2-hamer
model: {backbone: hamer, backbone_weights: hamer.ckpt, head: gau}
