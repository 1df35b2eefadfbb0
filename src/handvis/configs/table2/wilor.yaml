# Table 2, WiLoR (frozen) + GAU head.
base: ../hint.yaml
name: t2-wilor
out: runs/hint-wilor-gau
