# All defaults of every stage, one section per stage (DVC tracks each section separately).

# The Argoverse v1 dataset root that preprocessing reads: a folder holding map_files/ and either
# train/data, val/data, test_obs/data CSV folders or the official forecasting_*_v1.1.tar.gz
# tarballs. Point it at a real download to leave the synthetic data behind.
data:
  root: data/synthetic

# Embedded synthetic two-city dataset (MIA grid, PIT irregular) in the exact Argoverse layout.
synth:
  profile: default   # tiny | default | dense
  seed: 0
  out: data/synthetic
  train: null        # sequence counts per split; null keeps the profile's preset
  val: null
  test: null
