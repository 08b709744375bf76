name: psmnet
description: PSMNet single concatenation volume at 1/4 (the cascade's baseline, same code, one stage).
backbone: psmnet
max_disparity: 192
stages:
  - {stride: 4, planes: 192, interval: 1, volume_planes: 48, channels: 32, groups: 0, concat: 32,
     regularization_channels: 32, hourglasses: 3}
loss_weights: [1.0]
