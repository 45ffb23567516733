# Baseline: the same GNS with the one-hot material class as P (paper Table 2).
model:
  gns:
    latent_size: 48
    hidden_size: 48
    hidden_layers: 1
    message_passing_steps: 3
    activation: tanh
    layer_norm: false
    residual: processor
  loss: normalized
  material_balance: 0.0       # loss weight of material m: (its mean squared target)^-b; 0: the paper's pooled MSE
  phase_balance: false        # true (with material_balance): one weight per material within and after the first second
  rest_weight: null           # {material: factor} on the loss weight of its training states at rest (e.g. {snow: 20}); null: none
  mirror_average: false       # true: outside training every prediction is the mean over the state and its mirror image (2 passes)
  lr: 1.0e-4
  lr_decay: 0.95
  material_codes: null        # {material: [4 values]}: a fixed P in place of its one-hot row (a control for VDGNS's P)
