# Small CPU model: MobileNetV3-Large levels at strides 8 and 16 (both sampled), 128 input
name: cpu_mobile
num_views: 8
input_size: 128
use_camera: true
reference_view: 0
backbone: {name: mobilenetv3_large_100, kind: timm, pretrained: false, out_indices: [2, 3]}
head: {kind: conv1x1, level: 0, hidden: 64, softargmax_beta: 1.0}
sampler: {levels: [0, 1], channels: [32, 64]}
fusion: {layers: 3, heads: 4, head_dim: 32, ff_dim: 128, dropout: 0.1}
decoder: {hidden: [128, 64]}
root: {branch: false, triangulate: true}
