# Table 2, backbone ablation: cspnext_x (frozen) + GAU head.
base: ../hint.yaml
name: t2-cspnext_x
out: runs/t2-cspnext_x
model: {backbone: cspnext_x, backbone_weights: null, head: gau}
