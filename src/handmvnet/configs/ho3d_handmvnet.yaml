# HandMvNet (with camera, ResNet50) on HO3D-MV (7 five-camera sequences, camera 2 first); no validation split, as in PAPER.md §3:
# AdamW lr 1e-4 wd 0.05, MultiStepLR [15, 30, 45, 60] gamma 0.5, 100 epochs, clip 1.0, accumulation 2,
# 32 samples per optimiser step = 2 GPUs x 8 per GPU x 2 accumulated.
#   handmvnet train --config configs/ho3d_handmvnet.yaml --set data.root=/path/to/ho3d
name: ho3d_handmvnet
model: ho3d_handmvnet
# the paper starts from ImageNet weights: --set model_overrides.backbone.pretrained=true (needs them cached)
protocol: ho3d
data:
  format: ho3d
  root: data/ho3d
  train_split: train
  val_split: null   # HO3D-MV has none (its 'val' shards are training shards)
  batch_size: 8
  val_batch_size: 8
  num_workers: 8
  augment: true
loss: {heatmap: 10.0, joints_2d: 1.0, joints_3d: 1.0, g2d: 1.0, p2d: 0.5}
optim: {lr: 1.0e-4, weight_decay: 0.05}
schedule: {milestones: [15, 30, 45, 60], gamma: 0.5, interval: epoch}
trainer:
  accelerator: gpu
  devices: 2
  num_nodes: 1
  strategy: ddp
  precision: 32-true      # bf16-mixed to halve memory and time on Ampere or newer
  max_epochs: 100
  accumulate_grad_batches: 2
  gradient_clip_val: 1.0
  log_every_n_steps: 50
  checkpoint_every_n_steps: 2000
logging: {picture_every_n_steps: 2000}
