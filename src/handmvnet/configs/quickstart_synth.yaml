# Synthetic quick start: a small CPU model trained on rendered hands on a 2-core CPU in about 15 minutes.
#   handmvnet synth --out data/synth_quickstart --rig mvhand --image-size 320x240 --samples 2000 --workers 2
#   handmvnet train --config configs/quickstart_synth.yaml
#   handmvnet eval --checkpoint runs/quickstart_synth-*/checkpoints/best.ckpt --data data/synth_quickstart
# (scripts/quickstart.sh runs all three.) The run stops after `trainer.max_time` whatever the CPU's speed.
name: quickstart_synth
# configs/models/cpu_tiny.yaml (ResNet18 to layer2 at stride 1, 64 px crops, 16x16 heatmaps, 3 fusion
# layers) with wider tokens and decoder: ~0.9 M parameters. On 2 cores it trains ~4x more steps in the
# budget than cpu_small (128 px), which matters more than width for a 15-minute run.
# softargmax_beta 40: with the paper's MSE on heatmap *logits* (targets peak near 0.3) a temperature of 1
# leaves the softmax nearly flat and the 2D joints collapse to the crop centre. Measured 15-minute runs on
# 2 cores: beta 10 -> test MPJPE_rel 45.9 mm (DLT of its 2D 59.0); beta 40 -> 43.2 mm (DLT 46.2).
model: cpu_tiny
model_overrides:
  head: {hidden: 64, softargmax_beta: 40.0}
  sampler: {channels: [64]}
  fusion: {heads: 4, head_dim: 32, ff_dim: 128}
  decoder: {hidden: [128, 64]}
protocol: dexycb          # AUC over 0-20 mm
data:
  format: native
  root: data/synth_quickstart
  batch_size: 8
  val_batch_size: 16
  num_workers: 1
  augment: true           # photometric only, like the reference code
  limit_val_samples: 96   # keeps each validation to a few seconds
# the paper's weights (10 heatmap, 1 2D, 1 3D in mm, 1 G2D, 0.5 P2D); 3D compared after subtracting the
# predicted wrist (as MPJPE_rel is), so a short run does not spend its steps pinning the wrist at 0
loss: {recenter: true}
optim: {lr: 1.0e-3, weight_decay: 0.05}   # 10x the paper's lr: a 15-minute budget, not 100 epochs
schedule: {milestones: [1600, 2000], gamma: 0.3, interval: step}   # ~2300 steps fit in 15 min on 2 quiet cores
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_epochs: 1000
  max_time: "00:00:15:00"
  accumulate_grad_batches: 1
  gradient_clip_val: 1.0
  val_check_interval: 150        # optimiser steps between validations (also writes best.ckpt)
  check_val_every_n_epoch: null   # validations count optimiser steps across epochs
  log_every_n_steps: 10
  checkpoint_every_n_steps: 150  # last.ckpt for --resume
  seed: 0
logging: {csv: true, tensorboard: true, progress_bar: true, picture_every_n_steps: 200, picture_views: 4}
