"""The Argoverse v1 adapter: vector maps, forecasting CSVs (folders or tarballs), dataset roots."""
