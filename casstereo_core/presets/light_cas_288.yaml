name: light_cas_288
description: >-
  light_cas with a 288 px range (72 first-stage planes, the same weights), to run at 1.5x input
  scale on scenes of light_cas's 192 px (scale auto): trained from light_cas's weights on crops
  whose disparities reach 288 px; shipped weights, more accurate than light_cas at about 2.5x
  its time.
backbone: light
max_disparity: 288
stages:
  - {stride: 8, planes: 72, interval: 4, volume_planes: 36, channels: 64, groups: 8, concat: 0,
     regularization_channels: 16, hourglasses: 1, aggregation: 3d, correlation: cosine,
     single_modal_radius: 4}
  - {stride: 4, planes: 16, interval: 1, volume_planes: 16, channels: 32, groups: 8, concat: 0,
     regularization_channels: 48, hourglasses: 1, aggregation: 2d, correlation: cosine, spread: true,
     single_modal_radius: 4}
  - {stride: 2, planes: 8, interval: 0.5, volume_planes: 8, channels: 16, groups: 4, concat: 0,
     regularization_channels: 16, hourglasses: 1, aggregation: 2d, correlation: cosine}
loss_weights: [0.5, 1.0, 2.0]
