# Table 2, backbone ablation: resnet152 (frozen) + GAU head.
base: ../hint.yaml
name: t2-resnet152
out: runs/t2-resnet152
model: {backbone: resnet152, backbone_weights: null, head: gau}
