"""ssl-lanes."""
