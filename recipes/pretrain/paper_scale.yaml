# Paper-scale pretraining (TrajHF implementation details, docs/method.md section 3): used as
#   python recipes/pretrain/pretrain.py $(python benchmarks/model_size.py --overrides recipes/pretrain/paper_scale.yaml) data=DIR
# or read by benchmarks/model_size.py for the memory and FLOPs estimate. The data must be generated
# with the matching raster: trajhf-rl data highway ... --raster-rows 256 --raster-cols 256 --raster-resolution 0.25
raster: {rows: 256, cols: 256, resolution: 0.25}   # 64 m x 64 m BEV
model:
  dim: 256                        # token width (the paper's transformer width)
  depth: 6                        # denoiser blocks
  heads: 8
  T: 10                           # the paper's 10 denoising steps
bev_channels: [64, 128, 256, 512] # a ResNet34-like stride-16 trunk in place of the camera/LiDAR backbones
train:
  batch_size: 512                 # the paper's batch (8 GPUs x 64)
  lr: 1.0e-4
  device: cuda
  amp: bf16
