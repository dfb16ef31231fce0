"""Data side: Argoverse v1 readers, the synthetic dataset, preprocessing into Parquet shards,
maneuver labels."""
