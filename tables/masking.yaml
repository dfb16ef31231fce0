# `ssl-lanes table run masking`: the lane-masking ablation, one DVC experiment per row and seed.
title: Masking ratio
description: Random vs lane masking and the lane-masking ratio m_a (paper Table 5)
source: "Table 5 (tab:lane-masking-ablation): Argoverse validation, K = 6"
metrics: [minADE_6, minFDE_6, MR_6]
# Paper numbers as printed: MR in percent. The paper's Lane-Masking 0.4 MR_6 here (8.84) differs
# from its Table 2 (8.82); both are stored as printed. The paper's baseline row (0.73 / 1.12 /
# 11.07) is in the `pretext` table.
percent: [MR_6]
# Δ against the paper's chosen setting, lane masking with m_a = 0.4.
reference: lane-0.4
rows:
  - name: random-0.4
    label: Random masking, m_a = 0.4 (of all map nodes)
    set: [pretext=mask, mask.mode=random, mask.ratio=0.4]
    paper: {minADE_6: 0.71, minFDE_6: 1.03, MR_6: 9.11}
  - name: lane-0.3
    label: Lane masking, m_a = 0.3 (of each lane)
    set: [pretext=mask, mask.mode=lane, mask.ratio=0.3]
    paper: {minADE_6: 0.71, minFDE_6: 1.04, MR_6: 9.02}
  - name: lane-0.4
    label: Lane masking, m_a = 0.4 (of each lane)
    set: [pretext=mask, mask.mode=lane, mask.ratio=0.4]
    paper: {minADE_6: 0.70, minFDE_6: 1.02, MR_6: 8.84}
  - name: lane-0.5
    label: Lane masking, m_a = 0.5 (of each lane)
    set: [pretext=mask, mask.mode=lane, mask.ratio=0.5]
    paper: {minADE_6: 0.71, minFDE_6: 1.05, MR_6: 9.31}
