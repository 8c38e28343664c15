# HandMvNet w/o cam. (ResNet50), mvhand (4 views)
name: mvhand_handmvnet_wo_cam
num_views: 4
input_size: 256
use_camera: false
reference_view: 0
backbone:
  name: resnet50
  kind: resnet
  pretrained: false    # true: timm's ImageNet weights (needs the network); or a local weights file
  last_layer: 3
  stride1_last: true   # layer3 at stride 1, no dilation: 1024 x 32 x 32 at 256 input
head:
  kind: conv1x1
  level: -1
  hidden: 512
  softargmax_beta: 1.0
  learnable_beta: false
  reference_x1000: false
sampler:
  levels: [0]
  channels: [512]
fusion:
  layers: 5
  heads: 8
  head_dim: 128
  ff_dim: 128
  dropout: 0.1
  sin_pe: true
  joint_pe: true
decoder:
  hidden: [256, 64]
  negative_slope: 0.01
root:
  branch: false
  triangulate: true
