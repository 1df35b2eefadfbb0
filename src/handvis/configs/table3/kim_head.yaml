# Table 3, head ablation on frozen WiLoR: the Kim et al. head.
base: ../hint.yaml
name: t3-kim-head
out: runs/t3-kim-head
model: {head: kim}
train: {cache_dir: runs/hint-wilor-gau/features}
