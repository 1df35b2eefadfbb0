# Table 3, full head (the same run as table 1 'ours').
base: ../hint.yaml
name: t3-full
out: runs/hint-wilor-gau
