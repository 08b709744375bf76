name: light_cas_fine
description: >-
  Two-stage cascade with its full-range stage at 1/4 (3D regularisation, 8 channels, the 1/8
  backbone level feeding its features top-down) and a 2D-aggregated stage at 1/2: parts a few
  1/8 cells wide, such as leaves, cables and spokes, get cells of their own in the first volume
  (an experiment, trained from scratch; no weights ship for it yet).
backbone: light
max_disparity: 192
stages:
  - {stride: 4, planes: 48, interval: 4, volume_planes: 24, channels: 32, groups: 8, concat: 0,
     regularization_channels: 8, hourglasses: 1, aggregation: 3d, correlation: cosine,
     single_modal_radius: 4}
  - {stride: 2, planes: 16, interval: 1, volume_planes: 16, channels: 16, groups: 4, concat: 0,
     regularization_channels: 16, hourglasses: 1, aggregation: 2d, correlation: cosine, spread: true}
loss_weights: [0.5, 2.0]
