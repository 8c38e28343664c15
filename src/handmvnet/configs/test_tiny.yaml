# A seconds-long run for tests and smoke checks: cpu_tiny (64 px crops), no augmentation, few steps.
name: test_tiny
model: cpu_tiny
protocol: dexycb
data:
  format: native
  root: null            # give it: --set data.root=DIR
  batch_size: 2
  num_workers: 0
  augment: false
optim: {lr: 1.0e-3, weight_decay: 0.05}
schedule: {milestones: [1000], gamma: 0.5, interval: step}
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 2
  accumulate_grad_batches: 1
  gradient_clip_val: 1.0
  deterministic: true
  log_every_n_steps: 1
logging: {csv: true, tensorboard: true, progress_bar: false, picture_every_n_steps: 4}
