# Tiny model for tests: ResNet18 truncated after layer2 (stride 1), 64 input, 16x16 heatmaps
name: cpu_tiny
num_views: 8
input_size: 64
use_camera: true
reference_view: 0
backbone: {name: resnet18, kind: resnet, pretrained: false, last_layer: 2, stride1_last: true}
head: {kind: conv1x1, level: -1, hidden: 32, softargmax_beta: 1.0}
sampler: {levels: [0], channels: [32]}
fusion: {layers: 3, heads: 2, head_dim: 16, ff_dim: 32, dropout: 0.1}
decoder: {hidden: [32, 16]}
root: {branch: false, triangulate: true}
