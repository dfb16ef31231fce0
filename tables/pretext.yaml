# `ssl-lanes table run pretext` / `ssl-lanes table show pretext`: one DVC experiment per row and
# seed (`-S train.seed=<seed>` plus the row's `set` overrides, applied to params.yaml).
title: Pretext tasks
description: Baseline and each pretext task trained jointly with it (paper Table 2)
source: "Table 2 (tab:ablation): Argoverse validation, K = 1 and K = 6"
metrics: [minADE_1, minFDE_1, MR_1, minADE_6, minFDE_6, MR_6]
# metrics.json holds miss rates as fractions; the paper prints them in percent. The `paper`
# numbers below are exactly as printed (MR in percent) and MR is shown in percent.
percent: [MR_1, MR_6]
# Every pretext row keeps our default terminal loss (loss.terminal_weight = 1), so the Δ against
# `baseline-terminal` isolates the pretext task. The reference code used the terminal loss in
# pretext models only, so the paper's baseline is the one without it (row `baseline`).
reference: baseline-terminal
rows:
  - name: baseline
    label: Baseline, no terminal loss (the paper's baseline)
    set: [loss.terminal_weight=0]
    paper: {minADE_1: 1.42, minFDE_1: 3.18, MR_1: 51.35, minADE_6: 0.73, minFDE_6: 1.12, MR_6: 11.07}
  - name: baseline-terminal
    label: Baseline with terminal loss (our default)
    set: [loss.terminal_weight=1]
  - name: mask
    label: Lane masking
    set: [pretext=mask]
    paper: {minADE_1: 1.36, minFDE_1: 2.96, MR_1: 49.45, minADE_6: 0.70, minFDE_6: 1.02, MR_6: 8.82}
  - name: d2i
    label: Distance to intersection
    set: [pretext=d2i]
    paper: {minADE_1: 1.38, minFDE_1: 3.02, MR_1: 49.53, minADE_6: 0.71, minFDE_6: 1.04, MR_6: 8.93}
  - name: maneuver
    label: Maneuver classification
    set: [pretext=maneuver]
    paper: {minADE_1: 1.33, minFDE_1: 2.90, MR_1: 49.26, minADE_6: 0.72, minFDE_6: 1.05, MR_6: 9.36}
  - name: success
    label: Success/failure classification
    set: [pretext=success]
    paper: {minADE_1: 1.35, minFDE_1: 2.93, MR_1: 48.54, minADE_6: 0.70, minFDE_6: 1.01, MR_6: 8.59}
