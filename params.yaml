# All defaults of every stage, one section per stage (DVC tracks each section separately).

# The Argoverse v1 dataset root that preprocessing reads: a folder holding map_files/ and either
# train/data, val/data, test_obs/data CSV folders or the official forecasting_*_v1.1.tar.gz
# tarballs. Point it at a real download to leave the synthetic data behind. An Argoverse 2 root
# holds train/, val/, test/ scenario folders (<id>/scenario_<id>.parquet + log map JSON) or the
# released train.tar, val.tar, test.tar (docs/format.md#argoverse-2).
data:
  root: data/synthetic
  format: auto       # auto (by layout) | argoverse1 | argoverse2

# Embedded synthetic two-city dataset (MIA grid, PIT irregular) in the exact Argoverse layout.
synth:
  profile: default   # tiny | default | dense
  seed: 0
  out: data/synthetic
  format: argoverse1 # argoverse1 | argoverse2 (110-step scenes; with model.num_preds: 60)
  train: null        # sequence counts per split; null keeps the profile's preset
  val: null
  test: null

# Raw sequences → Parquet shards under data/shards/<split>/ (docs/format.md; reference values).
preprocess:
  out: data/shards
  shard_size: 2048        # scenes per shard file
  row_group_size: 128     # scenes per Parquet row group
  workers: 0              # processes; 0 = all cores
  on_error: fail          # fail | skip (skipped sequences listed in <split>/report.json)
  pred_range: [-100.0, 100.0, -100.0, 100.0]   # x_min, x_max, y_min, y_max, scene frame, metres
  cross_dist: 6.0         # node-level left/right: max centre distance, m
  cross_angle_deg: 45.0   # ... and max heading difference

# The `maneuvers` stage: constrained k-means maneuver labels (docs/labels.md#maneuvers), fitted on
# train endpoints only. (The `maneuver` section below is the pretext task that trains on them.)
maneuver_labels:
  out: data/maneuvers
  lateral_angle_deg: 20.0     # |atan2(y, x)| of the 3 s endpoint above this → lateral group
  stationary_radius: 0.0      # endpoints this close (m) stay longitudinal; 0 = plain 20° rule
  sample_size: 20000          # largest fit sample per group (min-cost flow is super-linear)
  seed: 0
  size_tolerance: 0.01        # cluster sizes within ±1 % of n / k
  lateral_equal_size: true    # equal-size limits on the 2 lateral clusters too
  n_init: 10
  max_iter: 300
  lane_width: 3.8             # start/end within this of their lane centerline (lane change)
  heading_tolerance_deg: 45.0 # nearest lane must be heading-aligned within this
  tie_margin: 0.5             # lanes within this (m) of the nearest also count (forks)
  heading_baseline: 1.0       # end heading over the last ≥ this many metres
  successor_hops: 3           # successor chain of the start lane searched for neighbours
  figure: true                # data/maneuvers/endpoints.png
  figure_points: 20000

# ---- model side: only train and evaluate depend on everything below ----

# Pretext task trained with the baseline: none | mask | d2i | maneuver | success.
pretext: none

# SSL-Lanes baseline (docs/method.md#model): LaneGCN with 2 fuse blocks, 1,842,601 parameters.
model:
  n_actor: 128
  n_map: 128
  num_fuse: 2
  num_mods: 6
  num_preds: 30
  m2a_dist: 12.0
  a2a_dist: 100.0

# Prediction loss (docs/method.md#losses); same terminal weight for baseline and pretext runs.
loss:
  cls_th: 2.0
  cls_ignore: 0.2
  mgn: 0.2
  terminal_min_last: 16
  cls_weight: 1.0
  reg_weight: 1.0
  terminal_weight: 1.0  # 0 = the paper's baseline (the reference used it in pretext runs only)
  min_last_step: 1      # actors whose last valid future step is below this are left out

# Lane masking (docs/method.md#lane-masking).
mask:
  ratio: 0.4          # 0.3 | 0.4 | 0.5 in the paper's ablation
  mode: lane          # lane | random
  seg_weight: 0.7
  ctr_weight: 0.3
  ctr_units: range    # range (metres / 100) | metres (the literal rule: centre MSE ~10³ m²)
  head: linear        # linear (the paper's Θ_ss) | mlp (LinearRes + linear)

# Distance to intersection (docs/labels.md#distance-to-intersection).
d2i:
  loss: regression    # regression (1/d) | classification (1, 2, 3, 4, >= 5)
  max_hops: 5
  head: linear        # linear (the paper's Θ_ss) | mlp (LinearRes + linear)

# Maneuver classification (labels from the maneuvers stage).
maneuver:
  class_weights: none   # none | inverse_frequency
  head: linear          # linear (the paper's Θ_ss) | mlp (LinearRes + linear)

# Success/failure end-point hypotheses (docs/labels.md#success-and-failure).
success:
  radius: 30.0
  epsilon: 2.0
  att_dist: 8.0
  alpha: 2.0
  beta: 4.0
  positives: anywhere   # anywhere: every node near the AGENT's end (the reference) | radius
  head: linear          # linear (the paper's Θ_ss) | mlp (LinearRes + linear)

# The lane-masking model whose map encoder initialises training when train.init_map is
# pretrain (the paper's final recipe). steps 0: no pretraining, an untrained placeholder.
# It pretrains on the training run's own scenes and (by default) seed.
pretrain:
  out: data/pretrain
  steps: 0
  batch_size: 32
  lr: 0.001
  lr_decay_at: 0.775
  lr_after: 0.0001
  pretext_weight: 1.0
  seed: null           # null: train.seed (one encoder per seed); the scenes are always train's
  rotation: none       # selection (train.fraction, city, other_city_fraction, maneuver_balance)
  mask:
    ratio: 0.4
    mode: lane
    seg_weight: 0.7
    ctr_weight: 0.3
    ctr_units: range
    head: linear

# Training (docs/method.md#training).
train:
  out: data/train
  batch_size: 32
  epochs: 0.0           # > 0: length in epochs; else `steps`
  steps: 1000
  lr: 0.001
  lr_decay_at: 0.775    # lr → lr_after after this fraction of training
  lr_after: 0.0001
  pretext_weight: 1.0
  pretext_weighting: fixed  # fixed (pretext_weight) | uncertainty (learned log-variances)
  seed: 0
  device: auto          # auto | cpu | cuda
  amp: false
  num_workers: 1
  rotation: none        # none | random | discrete12
  fraction: 1.0         # exactly this fraction of train, one subset by seq id for every seed
  city: null            # MIA | PIT (AV2: austin, miami, ...): in full + other_city_fraction of the others
  other_city_fraction: 0.2
  maneuver_balance: none  # none | straight2x (maintain speed 2x each other class)
  checkpoint_every: 100
  log_every: 20
  val_every: 0
  threads: 0
  init_map: none        # none | pretrain (map encoder from the pretrain stage's masking model)

# Evaluation on val (docs/method.md#metrics, noise: docs/method.md#validation-noise).
evaluate:
  out: results/evaluate
  batch_size: 32
  noise_sigma: 0.0
  noise_target: agents  # agents | lanes
  noise_prob: 0.25
  figure_scenes: 4
  seed: 0
  city: null            # MIA | PIT (AV2: austin, miami, ...): score this city's val scenes only
  subset: all           # all | difficult (turns, lane changes) | difficult_truth (synthetic truth)
