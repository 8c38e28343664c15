# HandMvNet (with camera, ResNet50) on DexYCB-MV (S0, right hands, master camera first), as in PAPER.md §3:
# AdamW lr 1e-4 wd 0.05, MultiStepLR [20, 40, 60, 80] gamma 0.75, 100 epochs, clip 1.0, accumulation 2,
# 32 samples per optimiser step = 2 GPUs x 8 per GPU x 2 accumulated.
#   handmvnet train --config configs/dexycb_handmvnet.yaml --set data.root=/path/to/dexycb
name: dexycb_handmvnet
model: dexycb_handmvnet
# the paper starts from ImageNet weights: --set model_overrides.backbone.pretrained=true (needs them cached)
protocol: dexycb
data:
  format: dexycb
  root: data/dexycb
  train_split: train
  val_split: val
  batch_size: 8
  val_batch_size: 8
  num_workers: 8
  augment: true
loss: {heatmap: 10.0, joints_2d: 1.0, joints_3d: 1.0, g2d: 1.0, p2d: 0.5}
optim: {lr: 1.0e-4, weight_decay: 0.05}
schedule: {milestones: [20, 40, 60, 80], gamma: 0.75, interval: epoch}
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
