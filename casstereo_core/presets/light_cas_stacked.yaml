name: light_cas_stacked
description: >-
  light_cas with a second stacked hourglass in its 1/8 stage's 3D regularisation, aimed at the
  errors that stage makes and the refining stages keep (an experiment; no weights ship for it;
  trained from light_cas's weights, the new hourglass starting as an identity).
backbone: light
max_disparity: 192
stages:
  - {stride: 8, planes: 48, interval: 4, volume_planes: 24, channels: 64, groups: 8, concat: 0,
     regularization_channels: 16, hourglasses: 2, aggregation: 3d, correlation: cosine,
     single_modal_radius: 4}
  - {stride: 4, planes: 16, interval: 1, volume_planes: 16, channels: 32, groups: 8, concat: 0,
     regularization_channels: 48, hourglasses: 1, aggregation: 2d, correlation: cosine, spread: true,
     single_modal_radius: 4}
  - {stride: 2, planes: 8, interval: 0.5, volume_planes: 8, channels: 16, groups: 4, concat: 0,
     regularization_channels: 16, hourglasses: 1, aggregation: 2d, correlation: cosine}
loss_weights: [0.5, 1.0, 2.0]
