# `ssl-lanes table run combined`: beyond the paper, which trains one pretext task at a time
# (its "Limitations"). Several pretext losses at once, summed with fixed weights or balanced by
# learned homoscedastic uncertainty.
title: Combined pretext tasks
description: "Beyond the paper: several pretext tasks at once, fixed vs uncertainty weighting"
source: none (the paper trains one pretext task at a time)
metrics: [minADE_1, minFDE_1, MR_1, minADE_6, minFDE_6, MR_6, brier_minFDE_6]
percent: [MR_1, MR_6]
reference: baseline
rows:
  - name: baseline
    label: Baseline (our default, terminal loss)
    set: []
  - name: mask-success-fixed
    label: Mask + success/failure, fixed weights
    set: ["pretext=[mask,success]", train.pretext_weighting=fixed]
  - name: mask-success-uncertainty
    label: Mask + success/failure, uncertainty weighting
    set: ["pretext=[mask,success]", train.pretext_weighting=uncertainty]
  - name: all-fixed
    label: Mask + d2i + maneuver + success/failure, fixed weights
    set: ["pretext=[mask,d2i,maneuver,success]", train.pretext_weighting=fixed]
  - name: all-uncertainty
    label: Mask + d2i + maneuver + success/failure, uncertainty weighting
    set: ["pretext=[mask,d2i,maneuver,success]", train.pretext_weighting=uncertainty]
