# `ssl-lanes table run fixes` / `ssl-lanes table show fixes`: the choices where the paper, its
# reference code and a literal reading differ, each against the project's default: the mask rows
# against mask, success-radius against success. Not a paper table: there is no paper column.
title: Pretext-task choices
description: Effect of each paper-vs-reference choice (mask centre units, decoder heads, success positives)
source: "Not a paper table: the defaults chosen for lane masking and success/failure"
metrics: [minADE_1, minFDE_1, MR_1, minADE_6, minFDE_6, MR_6]
percent: [MR_1, MR_6]
reference: mask
rows:
  - name: mask
    label: "Lane masking, defaults: centres in range units (metres / 100), linear head"
    set: [pretext=mask]
  - name: mask-metres
    label: Lane masking, centres in metres (the literal rule)
    set: [pretext=mask, mask.ctr_units=metres]
  - name: mask-mlp
    label: Lane masking, LinearRes + linear head
    set: [pretext=mask, mask.head=mlp]
  - name: success
    label: "Success/failure, defaults: positives anywhere near the end, linear head"
    set: [pretext=success]
    reference: success
  - name: success-radius
    label: Success/failure, positives only within the 30 m candidate radius
    set: [pretext=success, success.positives=radius]
    reference: success
