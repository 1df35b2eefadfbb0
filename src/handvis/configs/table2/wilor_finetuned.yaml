# Table 2, WiLoR fine-tuned end to end: no feature cache, features recomputed every step.
base: ../hint.yaml
name: t2-wilor-finetuned
out: runs/t2-wilor-finetuned
model: {freeze_backbone: false}
data: {augment_copies: 0}
train: {cache: false}
