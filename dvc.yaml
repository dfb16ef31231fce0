# ssl-lanes pipeline. `dvc repro` runs it end to end on the embedded synthetic dataset;
# set `data.root` in params.yaml to a real Argoverse v1 root to preprocess real data instead.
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
