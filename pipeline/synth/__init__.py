"""Synthetic two-city dataset in the exact Argoverse v1 layout: roads, traffic, dataset writer."""
