# Table 1, Kim et al.: ImageNet ResNet-50 + two-layer linear head.
base: ../hint.yaml
name: t1-kim
out: runs/t1-kim
model: {backbone: resnet50, backbone_weights: null, head: kim}
