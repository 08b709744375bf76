name: light_cas_288_candidates
description: >-
  light_cas_288 whose last stage also searches light_cas_candidates' two small windows at the
  lowest and highest 1/4-stage disparity within 3 pixels (at 1/2); to run at 1.5x input scale
  on scenes of 192 px (scale auto).
base: light_cas_288
stages:
  - {stride: 8, planes: 72, interval: 4, volume_planes: 36, channels: 64, groups: 8, concat: 0,
     regularization_channels: 16, hourglasses: 1, aggregation: 3d, correlation: cosine,
     single_modal_radius: 4}
  - {stride: 4, planes: 16, interval: 1, volume_planes: 16, channels: 32, groups: 8, concat: 0,
     regularization_channels: 48, hourglasses: 1, aggregation: 2d, correlation: cosine, spread: true,
     single_modal_radius: 4}
  - {stride: 2, planes: 8, interval: 0.5, volume_planes: 8, channels: 16, groups: 4, concat: 0,
     regularization_channels: 16, hourglasses: 1, aggregation: 2d, correlation: cosine,
     candidates: 6, candidate_radius: 3}
