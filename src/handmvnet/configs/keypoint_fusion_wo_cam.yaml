# Keypoint fusion without calibration trained on generated detections on a 2-core CPU in 15 minutes:
#   handmvnet train --config configs/keypoint_fusion_wo_cam.yaml
# No dataset: poses from the pose prior, random rigs of 2-8 cameras, projection with distortion and the
# MediaPipe error model fitted on renders (configs/keypoints/mediapipe_errors.yaml).
task: keypoint_fusion
name: keypoint_fusion_wo_cam
model: keypoint_fusion_wo_cam
generator:
  error_model: mediapipe_errors
  min_views: 2
  max_views: 8
  image_sizes: [[640, 480]]
  zoom: [0.5, 1.0]
  reference: detected
  extra_joint_dropout: 0.02
batch_size: 64
steps_per_epoch: 400
val_views: [2, 4, 8]
val_batches: 2
val_batch_size: 128
num_workers: 1
threads: 1
optim: {lr: 2.0e-3, weight_decay: 0.01}
# stages at 40 % and 60 % of trainer.max_time whatever the machine's speed (the measured runs
# of docs/keypoint_fusion.md had step milestones 1400 / 2000: 35-38 % and 50-55 % of their 3666-3988 steps)
schedule: {milestones_frac: [0.4, 0.6], gamma: 0.3}
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 1000
  max_time: "00:00:15:00"
  accumulate_grad_batches: 1
  gradient_clip_val: 1.0
  log_every_n_steps: 20
logging: {picture_every_n_steps: 0, tensorboard: false}
