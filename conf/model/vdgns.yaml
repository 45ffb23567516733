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
    pixel_offset: 0.5         # frames enter as pixels / 255 - 0.5: centred, else the encoder collapses (README)
  encoding_dim: 4
  loss: normalized            # or raw (the authors')
  lr: 1.0e-4
  lr_decay: 0.95
