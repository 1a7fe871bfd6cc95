# The longer synthetic recipe (make train-synth): the small network on six KITTI-like training streets
# (seeds 1, 3, 11-14; IMU biases and speeds drawn per street, stop-and-go and cruising; 2-5 movers) at
# 320x128, five times the demo's steps. The held-out street (seed 2) shares no seed or draw with a
# training street. Everything not set here is the trainer's default (docs/training.md).
labels: [labels/demo, labels/synth]
sequences: street_a,street_b,street_c,street_d,street_e,street_f
out: runs/synth/train
preset: small
model:
  in_channels: 2
  status:                 # online: one small step a pair (tau ~ 10 s), rotation only (docs/training.md)
    iterations: 1
    step_size: 0.5
    sigma: [1, 1, 1, 0.0001, 0.0001, 0.0001]
loss:
  beta_imu: 0.1
  beta_vio: 0.1
batch_size: 8
steps: 4000
lr: 0.001
schedule: cosine
log_every: 100
val_every: 500
data:
  window: 4
  workers: 1
  val_fraction: 0.05
  val_block: 2
  flip: 0.5
  carry_state: true       # streams of windows with the state carried, as evaluation runs online
