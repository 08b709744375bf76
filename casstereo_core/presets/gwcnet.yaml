name: gwcnet
description: GwcNet single cost volume at 1/4 (the cascade's baseline, same code, one stage).
backbone: gwcnet
max_disparity: 192
stages:
  - {stride: 4, planes: 192, interval: 1, volume_planes: 48, channels: 320, groups: 40, concat: 12,
     regularization_channels: 32, hourglasses: 3}
loss_weights: [1.0]
