# Table 3, head ablation on frozen WiLoR: no GAU.
base: ../hint.yaml
name: t3-no-gau
out: runs/t3-no-gau
model: {head: no_gau}
train: {cache_dir: runs/hint-wilor-gau/features}
