# The paper's exact video encoder and videos (Table 2, Task & Datasets), for reproducing it:
#   python -m vdgns.fit --model vdgns --config conf/paper_exact.yaml
#   python -m vdgns.probe --config conf/paper_exact.yaml
# Every flattened 64x64 RGB frame in [0, 1] through MLP(12288; 256; 192; 192), the videos as
# stored (one colour, opacity and background each). The defaults (conf/model/vdgns.yaml,
# conf/fit/default.yaml) feed motion maps, re-render the training videos and add a material
# term on P instead: on the paper's 30 videos per material this encoder memorises its training
# videos, and through the GNS loss alone P reads little of the material (docs/results.md).
model:
  video_encoder:
    frame_layers: [256, 192, 192]
    lstm_input: 32
    lstm_hidden: 32
    pixel_offset: 0.0
    inputs: frames
    pool: 1
    conv_channels: []
  encoder_lr: null            # one learning rate for all (model.lr)
  material_supervision: 0.0   # P learned through the GNS loss alone
  encoding_norm: false        # P as the encoder's tanh gives it
  material_balance: 0.0       # the pooled MSE
data:
  appearance:
    kind: stored
