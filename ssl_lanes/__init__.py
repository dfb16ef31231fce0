"""ssl-lanes: SSL-Lanes (arXiv:2206.14116) on Argoverse v1 — CLI, typed params and errors here;
the data side is `ssl_lanes.pipeline`, the model side `ssl_lanes.train`."""
