"""Per-scene preprocessing: normalisation, lane graph, pseudo-labels."""
