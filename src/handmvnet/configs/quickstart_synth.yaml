# Synthetic quick start: a small CPU model trained on rendered hands on a 2-core CPU in about 15 minutes.
#   handmvnet synth --out data/synth_quickstart --rig mvhand --style classic --image-size 320x240 --samples 3000 \
#     --workers 2
#   handmvnet train --config configs/quickstart_synth.yaml
#   handmvnet eval --checkpoint runs/quickstart_synth-*/checkpoints/best.ckpt --data data/synth_quickstart
# (scripts/quickstart.sh runs all three.) The run stops after `trainer.max_time` whatever the CPU's speed,
# and its learning-rate stages come at fractions of that time (`lr schedule:` lines in the run's train.log).
# Every subset size: handmvnet eval --checkpoint ... --data data/synth_quickstart --view-subsets 2,3,4
name: quickstart_synth
# configs/models/cpu_tiny.yaml cut after ResNet18's layer1 (stride 4: 64 px crops -> 16x16 heatmaps and
# features), with wider tokens and decoder: 0.40 M parameters. With no pretrained weights the budget is
# what limits it, and a step costs a third of the layer2 trunk's while learning about as much per step
# (measured: 5-minute runs reach val MPJPE 44.3 mm with layer1 vs 52.3 mm with layer2).
# softargmax_beta 40: with the paper's MSE on heatmap *logits* (targets peak at up to 0.73 here) a
# temperature of 1 leaves the softmax nearly flat and the 2D joints collapse to the crop centre.
# Measured, full 15-minute runs before view dropout and the time-fraction schedule (step milestones
# 4500 / 5400; 300 test samples, 4 views, MPJPE_rel / PA-MPJPE mm; DLT of the model's 2D):
#   this config (2D weight 5)                 35.9 / 27.8   DLT 39.0 / 31.9
#   the paper's 2D weight 1                   35.9 / 27.9   DLT 41.6 / 33.9
#   weight 1 + sampler.detach_points: true    36.3 / 28.3   DLT 39.6 / 31.7
model: cpu_tiny
model_overrides:
  backbone: {last_layer: 1, stride1_last: false}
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
  # the samples in memory after the first epoch (no augmentation: a sample's crops are the same in every
  # epoch; about 0.7 GB for the 2,400 training samples), loaded in the training process: measured back
  # to back on a 2-core AMD EPYC, 139 ms a step against 190 ms with one loader worker and no cache (the
  # worker competes with the 2 compute threads for the 2 cores), 162 ms with neither (that machine's
  # speed drifted by up to 50 % within the hour: compare step counts of runs made side by side)
  cache: true
  num_workers: 0
  # no photometric augmentation: the renderer already randomises exposure, white balance, blur, noise
  # and JPEG quality, and the default augmentation (made for 256 px crops) slows learning at 64 px:
  # measured at step 1800, val MPJPE 46.0 mm / 2D L1 6.66 px with it, 44.5 / 5.95 without
  augment: false
  # half of the training views are shown in front of another scene (src/handmvnet/training/context.py:
  # outside the hand's mask, and its objects' where the renders have objects_<v>.png, a patch of a
  # background of the bank: `both` = realistic rooms and photographs, and the classic style's random
  # patterns; the arm, shadows and table go with the old scene), drawn anew each epoch on the cached
  # crops, so the model learns the hand and not its renders' scene. Measured (15 min each, 2-core AMD
  # EPYC, 300 test samples of each split, MPJPE_rel mm; steps vary with the machine's hour, so compare
  # runs of similar steps; docs/native_format.md, "Context swap"):
  #   realistic renders, no swap (4,590 steps): own split 29.6, classic split 54.2; own split with
  #     everything outside the hand mask grey 40.6
  #   realistic renders, prob 0.5, realistic bank (about 5,050 / 4,480 steps): own 30.7 / 31.6,
  #     classic 45.6 / 46.9
  #   realistic renders, prob 0.5, both (about 4,515 steps; 4,720 with the objects kept): own 32.7 / 32.0,
  #     classic 42.2 / 43.3
  #   classic renders: no swap (6,790 steps) own 36.0, realistic split 38.9; prob 0.5 realistic bank
  #     (about 4,790) 37.4 / 38.2; prob 0.5 both (about 5,420) 37.0 / 37.9
  context_swap: {prob: 0.5, backgrounds: both}
  limit_val_samples: 96   # keeps each validation to a few seconds
  # one model for every subset of the rig: half the training samples show the fusion only 2 or 3 of their
  # 4 views (masked; the reference view 0 always stays). Without it the 4-view model evaluated on 2 views
  # gave 68.1 mm MPJPE_rel against 44.3 mm for the DLT of its own 2D joints. Dropped views are hidden
  # from the fusion only (their 2D labels still train the backbone and the 2D head:
  # `supervise_dropped`), and the last learning-rate stage (from 89 % of the budget) trains on the full
  # rig. Measured (15 min, 300 test samples, MPJPE_rel / PA mm; HandMvNet, DLT of its 2D; README):
  #   2-core AMD EPYC, 5,911 steps: 4 views 36.4 / 28.4 (38.7 / 32.1), 3 views 39.0 / 28.5 (40.5 / 32.3),
  #     2 views 43.6 / 28.7 (44.9 / 32.5); seed 1, 5,291 steps: 36.8 / 28.7, 39.5 (41.0), 44.5 (45.4);
  #     the config before view dropout (no dropout, NCHW, unfused
  #     AdamW, one loader worker, no cache) 20 min later, 3,995 steps: 37.4 / 29.0, 54.2, 66.9
  #   1 core each, side by side: this config 38.0 / 29.6 at 4 views, 46.3 at 2 (DLT 47.6); the config
  #     before 38.1 / 29.5 at 4 views, 62.2 at 2
  #   earlier, without channels_last and fused AdamW (so fewer steps): 4,891 steps 37.4 / 29.3 at 4
  #     views, without dropout 4,742 steps 36.5 / 28.6 (dropout costs ~1 mm at 4 views at equal steps);
  #     1 core: prob 0.25 38.8 / 30.6 at 4 views but 49.9 at 2 (DLT 47.9), until_frac 0.74 39.6 / 30.4,
  #     51.5 at 2 (DLT 50.2); every sample fused twice from one backbone pass (all views and a subset,
  #     both 3D losses): 18 % fewer steps and 38.0 / 29.5 at 4 views, so not kept
  view_dropout: {enabled: true, min_views: 2, prob: 0.5, supervise_dropped: true, until_frac: 0.89}
# the paper's weights (10 heatmap, 1 3D in mm, 1 G2D, 0.5 P2D) but 5 on the 2D L1: from random weights
# the 3D losses otherwise outweigh the 2D head (at step 1800: val 2D L1 5.42 px vs 5.95, MPJPE 42.0 mm vs
# 44.5), and better 2D joints make better triangulation and box tracking. 3D compared after subtracting
# the predicted wrist (as MPJPE_rel is), so a short run does not spend its steps pinning the wrist at 0
loss: {recenter: true, joints_2d: 5.0}
optim: {lr: 1.0e-3, weight_decay: 0.05}   # 10x the paper's lr: a 15-minute budget, not 100 epochs
# stages at fractions of the time budget (the old step milestones 4500 / 5400 of the ~6100 steps that fit
# in 15 min on 2 quiet cores), so a slower or faster machine reaches them at the same point of its budget
schedule: {milestones_frac: [0.74, 0.89], warmup_frac: 0.02, gamma: 0.3, kind: step}
trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_epochs: 1000
  max_time: "00:00:15:00"
  accumulate_grad_batches: 1
  gradient_clip_val: 1.0
  val_check_interval: 450        # optimiser steps between validations (also writes best.ckpt)
  check_val_every_n_epoch: null   # validations count optimiser steps across epochs
  log_every_n_steps: 10
  checkpoint_every_n_steps: 450  # last.ckpt for --resume
  seed: 0
logging: {csv: true, tensorboard: true, progress_bar: true, picture_every_n_steps: 600, picture_views: 4}
