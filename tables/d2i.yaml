# `ssl-lanes table run d2i`: the distance-to-intersection loss ablation.
title: Distance-to-intersection loss
description: d2i pretext as classification (bins 1, 2, 3, 4, >= 5) vs regression (paper Table 6)
source: "Table 6 (tab:d2i-ablation): Argoverse validation, K = 6"
metrics: [minADE_6, minFDE_6, MR_6]
# Paper numbers as printed: MR in percent. The paper's baseline row (0.73 / 1.12 / 11.07) is in
# the `pretext` table.
percent: [MR_6]
# Δ against the paper's chosen loss, regression.
reference: regression
rows:
  - name: classification
    label: d2i, classification loss
    set: [pretext=d2i, d2i.loss=classification]
    paper: {minADE_6: 0.72, minFDE_6: 1.06, MR_6: 9.64}
  - name: regression
    label: d2i, regression loss
    set: [pretext=d2i, d2i.loss=regression]
    paper: {minADE_6: 0.71, minFDE_6: 1.04, MR_6: 8.93}
