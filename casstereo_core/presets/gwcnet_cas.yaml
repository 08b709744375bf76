name: gwcnet_cas
description: GwcNet + cascade cost volume, the paper's stereo setting (2 stages, 1/4 and 1/2;
  the finer stage regularises at half the width, as CasMVSNet's finer stages do).
backbone: gwcnet
max_disparity: 192
stages:
  - {stride: 4, planes: 48, interval: 4, volume_planes: 12, channels: 320, groups: 40, concat: 12,
     regularization_channels: 32, hourglasses: 3}
  - {stride: 2, planes: 24, interval: 1, volume_planes: 12, channels: 160, groups: 20, concat: 6,
     regularization_channels: 16, hourglasses: 3, spread: true}
loss_weights: [0.5, 2.0]
