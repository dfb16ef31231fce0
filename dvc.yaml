# ssl-lanes pipeline. `dvc repro` runs it end to end on the embedded synthetic dataset; set
# `data.root` in params.yaml to a real Argoverse v1 root to preprocess real data instead.
# Each stage lists exactly the code, data and params it reads, so changing a model or pretext
# parameter never re-runs preprocessing.
stages:
  synth:
    cmd: ssl-lanes synth
    deps:
      - pipeline/synth
      - pipeline/argoverse/forecasting.py
      - pipeline/argoverse/map_files.py
      - pipeline/types.py
      - pipeline/constants.py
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
        - pipeline/argoverse
        - pipeline/preprocess
        - pipeline/shards.py
        - pipeline/types.py
        - pipeline/constants.py
      params:
        - data.root
        - preprocess.out
        - preprocess.shard_size
        - preprocess.row_group_size
        - preprocess.on_error
        - preprocess.pred_range
        - preprocess.num_scales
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
      - pipeline/maneuvers.py
      - pipeline/shards.py
    params:
      - maneuvers
    outs:
      - ${maneuvers.out}
      - results/maneuvers_report.json:  # per-split counts, confusion matrices, recall
          cache: false
    metrics:
      - results/maneuvers.json:
          cache: false

  train:
    cmd: ssl-lanes train
    deps:
      - ${preprocess.out}/train
      - ${preprocess.out}/val
      - ${maneuvers.out}
      - pipeline/shards.py
      - train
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
      - ${train.out}/model.pt
      # Kept across runs so a killed run resumes; the trainer ignores a checkpoint whose
      # configuration or data fingerprint differs from the run's.
      - ${train.out}/checkpoints:
          persist: true
          cache: false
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
      - pipeline/shards.py
      - train
    params:
      - evaluate
    outs:
      - ${evaluate.out}/forecasts.parquet
    metrics:
      - ${evaluate.out}/metrics.json:
          cache: false
    plots:
      - ${evaluate.out}/scenes.png:
          cache: false
