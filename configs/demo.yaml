# The demo's training run (make demo): the small network on synthetic KITTI-like labels at 320x128,
# sized for a few minutes on two CPU cores. Everything not set here is the paper's default.
labels: [labels/demo]
sequences: train
out: runs/demo/train
preset: small
model:
  in_channels: 2          # grey pairs, as labelgen writes by default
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
  flip: 0.0
