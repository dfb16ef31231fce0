# `ssl-lanes table run analysis`: why SSL helps (paper Table 4). Each setting pairs the baseline
# with "ours", the paper's recipe for its analysis: success/failure pretext and a map encoder
# initialised from the `pretrain` stage's lane-masking model (train.init_map=pretrain, pretrained
# for as many steps as train.steps: `pretrain.steps=${train.steps}`, which DVC resolves after
# every -S). Pretraining sees the row's own training scenes and seed. The paper adds 12 × 30°
# rotation only for its test-set submission, so rotation is a row of its own (full-ours-rotation,
# against full-ours). Each "ours" row's Δ is against its own setting's baseline (the settings
# validate on different scenes, so one table-wide reference would compare unlike things).
title: Analysis settings
description: Limited data, new city, difficult maneuvers, imbalanced training, validation noise (paper Table 4)
source: "Table 4 (tab:analysis): Argoverse validation, K = 6"
metrics: [minADE_6, minFDE_6, MR_6]
# Paper numbers as printed: MR in percent.
percent: [MR_6]
# Noise: the paper's table says Gaussian noise with sigma = 0.2, its text "zero mean and 0.2
# variance" (sigma = sqrt(0.2) = 0.447 m); it perturbs "agent trajectories or map nodes" without
# saying which its two rows used. Every noise row below carries the paper's number for its p and
# method; the labels say which sigma and target each row uses. Noise rows train on full data.
rows:
  - name: full-baseline
    label: "100 % of train, all val, baseline"
    set: []
    note: "Table 4 has no full-data row (Table 2's baseline, trained 128k steps: 0.73 / 1.12 / 11.07)"
  - name: full-ours
    label: "100 % of train, all val, ours"
    set: [pretext=success, train.init_map=pretrain, "pretrain.steps=${train.steps}"]
    reference: full-baseline
  - name: full-ours-rotation
    label: "100 % of train, all val, ours + 12 x 30 deg rotation"
    set: [pretext=success, train.init_map=pretrain, "pretrain.steps=${train.steps}", train.rotation=discrete12]
    reference: full-ours
  - name: limited-baseline
    label: "25 % of train, all val, baseline"
    set: [train.fraction=0.25]
    paper: {minADE_6: 0.82, minFDE_6: 1.33, MR_6: 14.66}
  - name: limited-ours
    label: "25 % of train, all val, ours"
    set: [train.fraction=0.25, pretext=success, train.init_map=pretrain, "pretrain.steps=${train.steps}"]
    paper: {minADE_6: 0.78, minFDE_6: 1.22, MR_6: 12.63}
    reference: limited-baseline
  - name: new-city-baseline
    label: "100 % PIT + 20 % MIA train, MIA val, baseline"
    set: [train.city=PIT, train.other_city_fraction=0.2, evaluate.city=MIA]
    paper: {minADE_6: 0.88, minFDE_6: 1.46, MR_6: 17.21}
  - name: new-city-ours
    label: "100 % PIT + 20 % MIA train, MIA val, ours"
    set: [train.city=PIT, train.other_city_fraction=0.2, evaluate.city=MIA, pretext=success, train.init_map=pretrain, "pretrain.steps=${train.steps}"]
    paper: {minADE_6: 0.85, minFDE_6: 1.34, MR_6: 14.96}
    reference: new-city-baseline
  - name: difficult-baseline
    label: "All train, turning and lane-changing val, baseline"
    set: [evaluate.subset=difficult]
    paper: {minADE_6: 0.90, minFDE_6: 1.53, MR_6: 19.90}
  - name: difficult-ours
    label: "All train, turning and lane-changing val, ours"
    set: [evaluate.subset=difficult, pretext=success, train.init_map=pretrain, "pretrain.steps=${train.steps}"]
    paper: {minADE_6: 0.84, minFDE_6: 1.34, MR_6: 14.93}
    reference: difficult-baseline
  - name: imbalanced-baseline
    label: "2x straight 1x other train, turning and lane-changing val, baseline"
    set: [train.maneuver_balance=straight2x, evaluate.subset=difficult]
    paper: {minADE_6: 0.94, minFDE_6: 1.65, MR_6: 21.53}
  - name: imbalanced-ours
    label: "2x straight 1x other train, turning and lane-changing val, ours"
    set: [train.maneuver_balance=straight2x, evaluate.subset=difficult, pretext=success, train.init_map=pretrain, "pretrain.steps=${train.steps}"]
    paper: {minADE_6: 0.90, minFDE_6: 1.49, MR_6: 17.97}
    reference: imbalanced-baseline
  - name: noise-agents-p0.25-sigma0.2-baseline
    label: "All train, val noise on agent tracks, p = 0.25, sigma = 0.2 m (paper's table), baseline"
    set: [evaluate.noise_sigma=0.2, evaluate.noise_target=agents, evaluate.noise_prob=0.25]
    paper: {minADE_6: 1.01, minFDE_6: 1.37, MR_6: 15.59}
  - name: noise-agents-p0.25-sigma0.2-ours
    label: "All train, val noise on agent tracks, p = 0.25, sigma = 0.2 m (paper's table), ours"
    set: [evaluate.noise_sigma=0.2, evaluate.noise_target=agents, evaluate.noise_prob=0.25, pretext=success, train.init_map=pretrain, "pretrain.steps=${train.steps}"]
    paper: {minADE_6: 0.96, minFDE_6: 1.24, MR_6: 11.98}
    reference: noise-agents-p0.25-sigma0.2-baseline
  - name: noise-agents-p0.5-sigma0.2-baseline
    label: "All train, val noise on agent tracks, p = 0.5, sigma = 0.2 m (paper's table), baseline"
    set: [evaluate.noise_sigma=0.2, evaluate.noise_target=agents, evaluate.noise_prob=0.5]
    paper: {minADE_6: 1.19, minFDE_6: 1.56, MR_6: 20.64}
  - name: noise-agents-p0.5-sigma0.2-ours
    label: "All train, val noise on agent tracks, p = 0.5, sigma = 0.2 m (paper's table), ours"
    set: [evaluate.noise_sigma=0.2, evaluate.noise_target=agents, evaluate.noise_prob=0.5, pretext=success, train.init_map=pretrain, "pretrain.steps=${train.steps}"]
    paper: {minADE_6: 1.13, minFDE_6: 1.40, MR_6: 15.65}
    reference: noise-agents-p0.5-sigma0.2-baseline
  - name: noise-lanes-p0.25-sigma0.2-baseline
    label: "All train, val noise on lane nodes, p = 0.25, sigma = 0.2 m (paper's table), baseline"
    set: [evaluate.noise_sigma=0.2, evaluate.noise_target=lanes, evaluate.noise_prob=0.25]
    paper: {minADE_6: 1.01, minFDE_6: 1.37, MR_6: 15.59}
  - name: noise-lanes-p0.25-sigma0.2-ours
    label: "All train, val noise on lane nodes, p = 0.25, sigma = 0.2 m (paper's table), ours"
    set: [evaluate.noise_sigma=0.2, evaluate.noise_target=lanes, evaluate.noise_prob=0.25, pretext=success, train.init_map=pretrain, "pretrain.steps=${train.steps}"]
    paper: {minADE_6: 0.96, minFDE_6: 1.24, MR_6: 11.98}
    reference: noise-lanes-p0.25-sigma0.2-baseline
  - name: noise-lanes-p0.5-sigma0.2-baseline
    label: "All train, val noise on lane nodes, p = 0.5, sigma = 0.2 m (paper's table), baseline"
    set: [evaluate.noise_sigma=0.2, evaluate.noise_target=lanes, evaluate.noise_prob=0.5]
    paper: {minADE_6: 1.19, minFDE_6: 1.56, MR_6: 20.64}
  - name: noise-lanes-p0.5-sigma0.2-ours
    label: "All train, val noise on lane nodes, p = 0.5, sigma = 0.2 m (paper's table), ours"
    set: [evaluate.noise_sigma=0.2, evaluate.noise_target=lanes, evaluate.noise_prob=0.5, pretext=success, train.init_map=pretrain, "pretrain.steps=${train.steps}"]
    paper: {minADE_6: 1.13, minFDE_6: 1.40, MR_6: 15.65}
    reference: noise-lanes-p0.5-sigma0.2-baseline
  - name: noise-agents-p0.25-sigma0.447-baseline
    label: "All train, val noise on agent tracks, p = 0.25, sigma = 0.447 m = sqrt(0.2) (paper's text: variance 0.2), baseline"
    set: [evaluate.noise_sigma=0.4472136, evaluate.noise_target=agents, evaluate.noise_prob=0.25]
    paper: {minADE_6: 1.01, minFDE_6: 1.37, MR_6: 15.59}
  - name: noise-agents-p0.25-sigma0.447-ours
    label: "All train, val noise on agent tracks, p = 0.25, sigma = 0.447 m = sqrt(0.2) (paper's text: variance 0.2), ours"
    set: [evaluate.noise_sigma=0.4472136, evaluate.noise_target=agents, evaluate.noise_prob=0.25, pretext=success, train.init_map=pretrain, "pretrain.steps=${train.steps}"]
    paper: {minADE_6: 0.96, minFDE_6: 1.24, MR_6: 11.98}
    reference: noise-agents-p0.25-sigma0.447-baseline
  - name: noise-agents-p0.5-sigma0.447-baseline
    label: "All train, val noise on agent tracks, p = 0.5, sigma = 0.447 m = sqrt(0.2) (paper's text: variance 0.2), baseline"
    set: [evaluate.noise_sigma=0.4472136, evaluate.noise_target=agents, evaluate.noise_prob=0.5]
    paper: {minADE_6: 1.19, minFDE_6: 1.56, MR_6: 20.64}
  - name: noise-agents-p0.5-sigma0.447-ours
    label: "All train, val noise on agent tracks, p = 0.5, sigma = 0.447 m = sqrt(0.2) (paper's text: variance 0.2), ours"
    set: [evaluate.noise_sigma=0.4472136, evaluate.noise_target=agents, evaluate.noise_prob=0.5, pretext=success, train.init_map=pretrain, "pretrain.steps=${train.steps}"]
    paper: {minADE_6: 1.13, minFDE_6: 1.40, MR_6: 15.65}
    reference: noise-agents-p0.5-sigma0.447-baseline
  - name: noise-lanes-p0.25-sigma0.447-baseline
    label: "All train, val noise on lane nodes, p = 0.25, sigma = 0.447 m = sqrt(0.2) (paper's text: variance 0.2), baseline"
    set: [evaluate.noise_sigma=0.4472136, evaluate.noise_target=lanes, evaluate.noise_prob=0.25]
    paper: {minADE_6: 1.01, minFDE_6: 1.37, MR_6: 15.59}
  - name: noise-lanes-p0.25-sigma0.447-ours
    label: "All train, val noise on lane nodes, p = 0.25, sigma = 0.447 m = sqrt(0.2) (paper's text: variance 0.2), ours"
    set: [evaluate.noise_sigma=0.4472136, evaluate.noise_target=lanes, evaluate.noise_prob=0.25, pretext=success, train.init_map=pretrain, "pretrain.steps=${train.steps}"]
    paper: {minADE_6: 0.96, minFDE_6: 1.24, MR_6: 11.98}
    reference: noise-lanes-p0.25-sigma0.447-baseline
  - name: noise-lanes-p0.5-sigma0.447-baseline
    label: "All train, val noise on lane nodes, p = 0.5, sigma = 0.447 m = sqrt(0.2) (paper's text: variance 0.2), baseline"
    set: [evaluate.noise_sigma=0.4472136, evaluate.noise_target=lanes, evaluate.noise_prob=0.5]
    paper: {minADE_6: 1.19, minFDE_6: 1.56, MR_6: 20.64}
  - name: noise-lanes-p0.5-sigma0.447-ours
    label: "All train, val noise on lane nodes, p = 0.5, sigma = 0.447 m = sqrt(0.2) (paper's text: variance 0.2), ours"
    set: [evaluate.noise_sigma=0.4472136, evaluate.noise_target=lanes, evaluate.noise_prob=0.5, pretext=success, train.init_map=pretrain, "pretrain.steps=${train.steps}"]
    paper: {minADE_6: 1.13, minFDE_6: 1.40, MR_6: 15.65}
    reference: noise-lanes-p0.5-sigma0.447-baseline
