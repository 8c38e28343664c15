# Keypoint fusion WITHOUT calibration trained on MediaPipe's real detections of rendered samples (the
# detection caches of configs/keypoint_fusion_mediapipe.yaml; write them first, see that file), with
# MediaPipe's own metric 3D hand of each view (its world landmarks) as token features, on a 2-core CPU in
# 15 minutes:
#   handmvnet train --config configs/keypoint_fusion_wo_cam_mediapipe.yaml
# No intrinsics, no poses: view 0 must have a detection, and the output is the root-relative hand in view
# 0's camera frame, where view 0's world landmarks already are (turned by MediaPipe's own rotation error).
# 90 % of every batch are cache samples, 10 % generated ones (which have no world landmarks).
# Measured: docs/keypoint_fusion.md ("Measured").
task: keypoint_fusion
name: keypoint_fusion_wo_cam_mediapipe
model: keypoint_fusion_wo_cam
model_overrides: {use_world: true}
generator:
  error_model: mediapipe_errors
  min_views: 2
  max_views: 8
  image_sizes: [[640, 480]]
  zoom: [0.5, 1.0]
  reference: detected
  extra_joint_dropout: 0.02
  detections: [data/keypoints/real8/detections.npz, data/keypoints/real8b/detections.npz,
               data/keypoints/real4/detections.npz]
  detections_fraction: 0.9
batch_size: 64
steps_per_epoch: 400
val_views: [2, 4, 8]   # generated validation batches (no cache): val/mpjpe is not the real-detection error
val_batches: 2
val_batch_size: 128
num_workers: 1
threads: 1
optim: {lr: 2.0e-3, weight_decay: 0.01}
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
