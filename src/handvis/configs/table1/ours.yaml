# Table 1, ours: frozen WiLoR ViT-H + GAU head (same as table 2 / 3 WiLoR rows).
base: ../hint.yaml
name: t1-ours
out: runs/hint-wilor-gau
