# Table 1, Contact4D's estimator: ImageNet CSPNeXt (RTMPose-m size) + GAU head.
base: ../hint.yaml
name: t1-contact4d
out: runs/t1-contact4d
model: {backbone: cspnext_m, backbone_weights: null, head: gau}
