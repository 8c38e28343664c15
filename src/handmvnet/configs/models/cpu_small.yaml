# Small CPU model: ResNet18 truncated after layer3 (stride 1), 128 input, 3 fusion layers, narrow tokens
name: cpu_small
num_views: 8
input_size: 128
use_camera: true
reference_view: 0
backbone: {name: resnet18, kind: resnet, pretrained: false, last_layer: 3, stride1_last: true}
head: {kind: conv1x1, level: -1, hidden: 128, softargmax_beta: 1.0}
sampler: {levels: [0], channels: [128]}
fusion: {layers: 3, heads: 4, head_dim: 32, ff_dim: 128, dropout: 0.1}
decoder: {hidden: [128, 64]}
root: {branch: false, triangulate: true}
