"""AGENT maneuver labels by constrained k-means: the `maneuvers` stage (docs/labels.md#maneuvers).

Feature: the AGENT's scene-frame endpoint 3.0 s ahead (future step index 29), for scenes whose
AGENT future is fully valid. |atan2(y, x)| ≤ `lateral_angle_deg` → longitudinal group (decelerate,
maintain_speed, accelerate), else lateral (turn_left, turn_right). Fitted on the **train split
only**; every scene of every split is then labelled with the same centres. A lane change, from the
lane graph stored in the shard, overrides a longitudinal label. Scenes without a full AGENT future
(the test split) get -1.

Modules, each importing only the ones above it:
    labels       the label files' schema, class names and codes, `read_labels` (all that the
                 training side imports)
    fit          endpoint groups, the constrained k-means model, the centres file
    lane_change  the lane-change rule
    stage        scanning shards, `run_maneuvers`, agreement with ground truth, the figure, the
                 metrics summary

This file imports nothing, so that importing `labels` loads no k-means or figure code.
"""
