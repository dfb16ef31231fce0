# ssl-lanes pipeline. `dvc repro` runs it end to end on the embedded synthetic dataset; set
# `data.root` in params.yaml to a real Argoverse v1 root to preprocess real data instead.
# Each stage lists exactly the code, data and params it reads, so changing a model or pretext
# parameter never re-runs preprocessing; tests/test_dvc_deps.py derives both lists from the code
# (import closure of the stage's `ssl-lanes` subcommand, params read from the Params object) and
# fails when this file misses or over-declares anything.
stages:
  synth:
    cmd: ssl-lanes synth
    deps:
      - ssl_lanes/__init__.py
      - ssl_lanes/cli.py
      - ssl_lanes/errors.py
      - ssl_lanes/files.py
      - ssl_lanes/params.py
      - ssl_lanes/user_files.py
      - pipeline/__init__.py
      - pipeline/arrays.py
      - pipeline/constants.py
      - pipeline/types.py
      - pipeline/argoverse/__init__.py
      - pipeline/argoverse/forecasting.py
      - pipeline/argoverse/map_files.py
      - pipeline/argoverse2  # the Argoverse 2 file names, steps and boundary midlines
      - pipeline/synth
    params:
      - synth
    outs:
      - ${synth.out}

  preprocess:
    foreach: [train, val, test]
    do:
      cmd: ssl-lanes preprocess --split ${item} --metrics results/preprocess
      deps:
        - ${data.root}
        - ssl_lanes/__init__.py
        - ssl_lanes/cli.py
        - ssl_lanes/errors.py
        - ssl_lanes/files.py
        - ssl_lanes/params.py
        - ssl_lanes/user_files.py
        - pipeline/__init__.py
        - pipeline/arrays.py
        - pipeline/constants.py
        - pipeline/types.py
        - pipeline/argoverse
        - pipeline/argoverse2
        - pipeline/datasets.py
        - pipeline/preprocess
        - pipeline/shards.py
      params:
        - data.root
        - data.format
        - preprocess.out
        - preprocess.shard_size
        - preprocess.row_group_size
        - preprocess.on_error
        - preprocess.pred_range
        - preprocess.cross_dist
        - preprocess.cross_angle_deg
      outs:
        - ${preprocess.out}/${item}
      metrics:
        - results/preprocess/${item}.json:
            cache: false

  maneuvers:
    cmd: ssl-lanes maneuvers --metrics results/maneuvers.json --report results/maneuvers_report.json
    deps:
      - ${preprocess.out}/train
      - ${preprocess.out}/val
      - ${preprocess.out}/test
      # The dataset root, for ground_truth.csv (agreement metrics; present in synthetic roots
      # only). DVC has no optional dependencies, and the root is preprocess's input anyway.
      - ${data.root}
      - ssl_lanes/__init__.py
      - ssl_lanes/cli.py
      - ssl_lanes/errors.py
      - ssl_lanes/files.py
      - ssl_lanes/params.py
      - ssl_lanes/user_files.py
      - pipeline/__init__.py
      - pipeline/constants.py
      - pipeline/types.py
      - pipeline/maneuvers
      - pipeline/shards.py
    params:
      - data.root
      - maneuver_labels
    outs:
      - ${maneuver_labels.out}
      # per-split counts, confusion matrices, recall; cached like the labels, because DVC keeps
      # no run-cache entry for a stage with an uncached plain output (every experiment would
      # recompute the labels)
      - results/maneuvers_report.json
    metrics:
      - results/maneuvers.json:
          cache: false

  # The lane-masking model whose map encoder initialises train when train.init_map is pretrain
  # (the paper's final recipe). pretrain.steps 0 (default): an untrained placeholder in seconds.
  pretrain:
    cmd: ssl-lanes pretrain
    deps:
      - ${preprocess.out}/train
      - ${preprocess.out}/val
      - ${maneuver_labels.out}  # read under train.maneuver_balance
      - ssl_lanes/__init__.py
      - ssl_lanes/cli.py
      - ssl_lanes/errors.py
      - ssl_lanes/files.py
      - ssl_lanes/params.py
      - ssl_lanes/user_files.py
      - pipeline/__init__.py
      - pipeline/constants.py
      - pipeline/types.py
      - pipeline/maneuvers/__init__.py
      - pipeline/maneuvers/labels.py
      - pipeline/shards.py
      - train/__init__.py
      - train/batch.py
      - train/data.py
      - train/layers.py
      - train/losses.py
      - train/metrics.py
      - train/model.py
      - train/predict.py
      - train/pretext
      - train/pretrain.py
      - train/trainer.py
    params:
      - pretrain
      - model
      - loss
      # the training run's scenes and seed (pretraining sees exactly what training sees)
      - train.seed
      - train.fraction
      - train.city
      - train.other_city_fraction
      - train.maneuver_balance
    outs:
      - ${pretrain.out}/model.pt  # its resume checkpoints, like train's, are not an output
    metrics:
      - results/pretrain/metrics.json:
          cache: false

  train:
    cmd: ssl-lanes train
    deps:
      - ${preprocess.out}/train
      - ${preprocess.out}/val
      - ${maneuver_labels.out}
      - ${pretrain.out}/model.pt  # read only when train.init_map is pretrain
      - ssl_lanes/__init__.py
      - ssl_lanes/cli.py
      - ssl_lanes/errors.py
      - ssl_lanes/files.py
      - ssl_lanes/params.py
      - ssl_lanes/user_files.py
      - pipeline/__init__.py
      - pipeline/constants.py
      - pipeline/types.py
      - pipeline/maneuvers/__init__.py
      - pipeline/maneuvers/labels.py
      - pipeline/shards.py
      # train/ except evaluate.py and figure.py (the evaluate stage's)
      - train/__init__.py
      - train/batch.py
      - train/data.py
      - train/layers.py
      - train/losses.py
      - train/metrics.py
      - train/model.py
      - train/predict.py
      - train/pretext
      - train/trainer.py
    params:
      - pretext
      - model
      - loss
      - mask
      - d2i
      - maneuver
      - success
      - train
    outs:
      # Only the exported model. <train.out>/checkpoints/ is resume state, not an output: DVC
      # leaves undeclared files alone, so a killed run resumes from it (the trainer ignores a
      # checkpoint whose configuration or data fingerprint differs), and it is never committed,
      # pushed or pulled (.gitignore), so a teammate's clone is up to date without it.
      - ${train.out}/model.pt
    metrics:
      - results/train/metrics.json:
          cache: false
    plots:
      - results/train/plots/metrics:
          x: step
          cache: false

  evaluate:
    cmd: ssl-lanes evaluate
    deps:
      - ${train.out}/model.pt
      - ${preprocess.out}/val
      - ${maneuver_labels.out}  # val labels: by_maneuver metrics, evaluate.subset
      - ssl_lanes/__init__.py
      - ssl_lanes/cli.py
      - ssl_lanes/errors.py
      - ssl_lanes/files.py
      - ssl_lanes/params.py
      - ssl_lanes/user_files.py
      - pipeline/__init__.py
      - pipeline/constants.py
      - pipeline/types.py
      - pipeline/maneuvers/__init__.py
      - pipeline/maneuvers/labels.py
      - pipeline/shards.py
      # train/ except pretrain.py (the pretrain stage's)
      - train/__init__.py
      - train/batch.py
      - train/data.py
      - train/evaluate.py
      - train/figure.py
      - train/layers.py
      - train/losses.py
      - train/metrics.py
      - train/model.py
      - train/predict.py
      - train/pretext
      - train/trainer.py
    params:
      - evaluate
      - maneuver_labels.out
    outs:
      - ${evaluate.out}/forecasts.parquet
    metrics:
      - ${evaluate.out}/metrics.json:
          cache: false
    plots:
      - ${evaluate.out}/scenes.png:
          cache: false
