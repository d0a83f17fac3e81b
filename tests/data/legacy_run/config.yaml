train:
  data_dir: /tmp/h7legacy/shards
  out_dir: /tmp/h7legacy/run
  train_split: train
  val_split: val
  backbone: test_resnet
  grid: null
  input_size: 32
  feature_index: 0
  head_channels: 4
  pretrained: false
  pretrained_file: null
  epochs: 2
  steps_per_epoch: 4
  batch_size: 4
  optimizer: adamw
  lr: 0.003
  weight_decay: 0.01
  warmup_steps: 1
  min_lr_ratio: 0.01
  grad_clip: 1.0
  ema_decay: 0.9
  loss: l1
  fg_weight: 0.5
  augment: true
  aug:
    rotation: 90.0
    translate: 0.12
    scale:
    - 0.9
    - 1.0
    mirror: 0.5
    brightness: 0.2
    contrast: 0.2
    saturation: 0.3
    color_cast: 0.05
    color_prob: 0.8
  shuffle_buffer: 8
  resampled: true
  num_workers: 0
  val_batch_size: 8
  device: auto
  amp: auto
  channels_last: true
  compile: false
  seed: 0
  val_every: null
  save_every: null
  log_every: 1
  val_metric: mae
  resume: false
  stop_after: 3
  progress: false
  tensorboard: false
  threads: 1
  overwrite: false
  max_bad_samples: 100
  max_bad_fraction: 0.01
model:
  backbone: test_resnet
  grid: 19
  input_size: 32
  feature_index: 0
  feature_channels: 32
  feature_reduction: 2
  head_channels: 4
  activation: softplus
  softplus_beta: 10.0
  mean:
  - 0.5
  - 0.5
  - 0.5
  std:
  - 0.5
  - 0.5
  - 0.5
  interpolation: bilinear
framing:
  fill: 0.46875
  threshold: 250
  samples: 32
  fill_p10: 0.390625
  fill_p90: 0.5765625000000001
resolved:
  world_size: 1
  device: cpu
  amp: 'off'
  steps_per_epoch: 4
  total_steps: 8
  train_samples: 32
  global_batch: 4
  sources:
  - path: /tmp/h7legacy/shards
    weight: null
    probability: 1.0
    samples: 32
    passes_per_epoch: 0.5
