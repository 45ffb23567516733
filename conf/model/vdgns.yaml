# VDGNS: VideoEncoder + GNS, trained end to end (paper Table 2).
model:
  gns:
    latent_size: 48
    hidden_size: 48
    hidden_layers: 1
    message_passing_steps: 3
    activation: tanh
    layer_norm: false
    residual: processor
  video_encoder:
    frame_layers: [256, 192, 192]
    lstm_input: 32
    lstm_hidden: 32
    pixel_offset: 0.5         # frames enter as pixels / 255 - 0.5: centred, else the encoder collapses
    inputs: motion            # binary maps of where each frame changed (colour and background drop out); `frames`: Table 2
    pool: 4                   # 4x4 blocks averaged: 16x16 maps; 1: Table 2's 64x64
    conv_channels: []         # e.g. [16, 32, 32]: 3x3 stride-2 convolutions before the frame MLP
    motion_threshold: 0.02    # pixel change (in [0, 1]) that counts as motion
  encoder_lr: 1.0e-3          # Adam lr of the video encoder (the GNS at model.lr); null: model.lr, the paper
  encoding_norm: false        # true: P standardised over the batch's videos before the GNS (BatchNorm, no affine)
  encoding_dim: 4
  loss: normalized            # or raw (the authors')
  material_balance: 0.0       # loss weight of material m: (its mean squared target)^-b; 0: the paper's pooled MSE
  phase_balance: false        # true (with material_balance): one weight per material within and after the first second
  rest_weight: null           # {material: factor} on the loss weight of its training states at rest (e.g. {snow: 20}); null: none
  mirror_average: false       # true: outside training every prediction is the mean over the state and its mirror image (2 passes)
  material_supervision: 1.0   # weight of a cross-entropy telling the paired video's material from P; 0: the paper
  material_compactness: 0.0   # weight of P's within-material share of variance over the batch's videos; 0: none
  material_centre: 0.0        # weight of each video's distance to a running mean P of its material, as the GNS reads P; 0: none
  encoding_noise: 0.0         # std of Gaussian noise on P where the GNS reads it in training (P in [-1, 1]); 0: none
  encoder_steps: null         # optimiser steps the video encoder trains for, then held fixed (a --fork may set it); null: throughout
  encoder_hold: average       # held at: average, the --ema_decay average at that step (as validated); trained, the trained weights
  lr: 1.0e-4
  lr_decay: 0.95
