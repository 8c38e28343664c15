# MediaPipe Hands (Tasks API, full-image detection, handmvnet.detectors) as a detector error model; each number is
# defined in handmvnet/keypoints/error_model.py. Fitted on 300 renders (1200 views) no evaluation uses:
#   handmvnet synth --out fit4 --rig random --views 4 --image-size 640x480 --samples 300 --seed 1500 \
#       --split-fractions 0,0,1 --no-masks --style classic
#   handmvnet keypoints detect --data fit4 --out fit4/detections.npz
#   handmvnet keypoints fit-errors --data fit4 --detections fit4/detections.npz --out mediapipe_errors.yaml
# (outside_noise stayed at its default: too few detected joints outside the image to measure it.)
detector: mediapipe
fitted_on: synth random rig, 4 views, 640x480, seed 1500, 300 samples
noise_scale: [0.03606, 0.0301, 0.03114, 0.03405, 0.04415]
noise_dof: 2.5
view_noise_spread: 0.5636
view_shift: 0.01658
view_scale: 0.05978
outside_noise: 2.0
bias_mm:
- [5.6, 0.94, 3.0]
- [11.28, -0.68, 2.18]
- [2.59, -0.0, -1.09]
- [-5.28, -1.1, -0.03]
- [-10.05, -0.61, -0.42]
- [0.1, -1.25, 2.55]
- [-3.48, 0.67, 0.43]
- [-5.38, -1.7, -1.23]
- [-9.06, -1.15, -1.37]
- [-3.56, -1.32, 0.52]
- [-5.47, 0.25, 0.65]
- [-7.0, -0.67, -0.13]
- [-9.79, -1.07, -0.01]
- [-2.77, -0.8, -1.35]
- [-5.9, -1.04, 0.19]
- [-7.41, -1.96, -0.28]
- [-10.69, -1.53, -0.12]
- [0.2, -0.94, -2.71]
- [-2.44, -1.3, -0.48]
- [-3.11, -1.11, 0.29]
- [-7.93, -1.24, 0.35]
shared_noise_mm:   # one wrong hand in every view, beyond what the per-view errors explain (per level, joint frame)
- [0.0, 0.0, 0.0]
- [4.47, 3.17, 0.0]
- [3.07, 5.0, 0.0]
- [5.13, 3.43, 0.0]
- [4.86, 0.0, 0.0]
shared_scale: 0.0353
detect_coef: [-13.7594, 0.5791, 1.6616, 12.2454]
detect_sample_spread: 1.5371
size_ref_px: 100.0
min_size_px: 8.0
mirror: 0.0018
swap: 0.0164
gross: 0.1382
confidence_inside: 1.0
confidence_outside: 0.5
joint_dropout: 0.0
