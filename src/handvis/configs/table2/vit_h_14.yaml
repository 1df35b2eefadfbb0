# Table 2, backbone ablation: vit_h_14 (frozen) + GAU head.
base: ../hint.yaml
name: t2-vit_h_14
out: runs/t2-vit_h_14
model: {backbone: vit_h_14, backbone_weights: null, head: gau}
