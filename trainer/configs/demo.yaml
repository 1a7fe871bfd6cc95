# The demo's training run (make demo): the small network on synthetic KITTI-like labels at 320x128,
# sized for a few minutes on two CPU cores. Everything not set here is the trainer's default (docs/training.md).
labels: [labels/demo]
sequences: street_a,street_b
out: runs/demo/train
preset: small
model:
  in_channels: 2          # grey pairs, as labelgen writes by default
  bias_input: subtract    # S enters LSTM-IMU as the bias of the readings (paper: concat; docs/training.md)
  status:                 # online: one small step a pair (tau ~ 10 s), rotation only (docs/training.md)
    iterations: 1
    step_size: 0.5
    sigma: [1, 1, 1, 0.0001, 0.0001, 0.0001]
    bound: [0.0, 0.01]    # |S_g| per component within the gyro biases training draws (data.imu_bias)
loss:                     # the paper publishes no beta; 0.1 and 1.0 measured the same (docs/training.md)
  beta_imu: 0.1
  beta_vio: 0.1
batch_size: 8
steps: 800
lr: 0.001
schedule: cosine
log_every: 50
val_every: 200
data:
  window: 4
  workers: 1
  val_fraction: 0.05
  val_block: 2            # blocks of 8 pairs: the short streets still give 5 % of their windows
  flip: 0.5               # left and right turns equally often (S, the bias state, is carried per stream)
  carry_state: true       # streams of windows with the state carried, as evaluation runs online
  imu_bias: [0.1, 0.01]   # a random constant IMU bias per stream (m/s^2, rad/s): vision has to correct it
