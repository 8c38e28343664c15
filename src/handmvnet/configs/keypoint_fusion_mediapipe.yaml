# Keypoint fusion (calibrated rigs) trained on MediaPipe's REAL detections of rendered samples, mixed with
# generated batches, on a 2-core CPU in 15 minutes. First write the detection caches (realistic renders of
# random rigs that no evaluation uses: forearm, grasped objects, shadows, photographs behind; MediaPipe on
# every view; see handmvnet/keypoints/cache.py):
#   handmvnet synth --out data/keypoints/real8 --rig random --views 8 --image-size 640x480 --samples 800 \
#       --seed 1600 --split-fractions 0,0,1 --no-masks --no-vertices --workers 2 --style realistic
#   handmvnet keypoints detect --data data/keypoints/real8 --out data/keypoints/real8/detections.npz \
#       --workers 2
#   handmvnet synth --out data/keypoints/real8b --rig random --views 8 --image-size 640x480 \
#       --samples 2400 --seed 1610 --split-fractions 0,0,1 --no-masks --no-vertices --workers 2 --style realistic
#   handmvnet keypoints detect --data data/keypoints/real8b --out data/keypoints/real8b/detections.npz \
#       --workers 2
#   handmvnet synth --out data/keypoints/real4 --rig random --views 4 --image-size 640x480 --samples 300 \
#       --seed 1500 --split-fractions 0,0,1 --no-masks --no-vertices --workers 2 --style realistic
#   handmvnet keypoints detect --data data/keypoints/real4 --out data/keypoints/real4/detections.npz --workers 2
#   handmvnet train --config configs/keypoint_fusion_mediapipe.yaml
# (on the shared 2-core CPU: about 23 min for all of it before the training). For hands without a forearm
# (the classic renders) add caches rendered with --style classic to generator.detections: one model
# then serves both (docs/keypoint_fusion.md, "Measured"). 90 % of every batch are cache samples
# (a random subset of a rendered sample's views in random order), 10 % generated ones
# (configs/keypoint_fusion.yaml's generator). The model adds to the preset the whole hint in every token
# and the global branch (an MLP correction of the whole hinted hand): what MediaPipe gets wrong on a hand
# is largely the same in every view, so it is a function of the hand it returns, not of one view. It
# also takes MediaPipe's own 3D hand of each view (world landmarks, use_world), fitted onto the hint.
# Measured: docs/keypoint_fusion.md ("Measured").
task: keypoint_fusion
name: keypoint_fusion_mediapipe
model: keypoint_fusion
model_overrides: {hand_context: true, global_hidden: 256, use_world: true}
generator:
  error_model: mediapipe_errors
  min_views: 2
  max_views: 8
  image_sizes: [[640, 480]]
  zoom: [0.5, 1.0]
  reference: first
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
