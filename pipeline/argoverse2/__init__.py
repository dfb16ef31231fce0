"""Argoverse 2 motion forecasting: scenario Parquet files, log map JSON, the dataset adapter."""
