# A training recipe for rollouts that stay physical, with the closest VDGNS/baseline ratio measured
# (docs/results.md, "A tenth of the noise, every target corrected", "Sand's excess: one
# constant acceleration on clean inputs", "Snow's still states weighted 20x" and "Predictions
# averaged over the state and its mirror image"), for either model:
#   python -m vdgns.fit --model vdgns --config conf/rollout_recipe.yaml
#   python -m vdgns.fit --model baseline --config conf/rollout_recipe.yaml
# Eight changes to the paper's recipe (conf/fit/default.yaml keeps the paper's):
# * a tenth of the paper's velocity noise, the same for every material, and targets corrected
#   for it (a_t - n_t: the model learns to undo the noise, so a pile that starts to drift is
#   pushed back; with clean targets it learns to ignore small velocities);
# * a quarter of the training states without velocity noise, so that the model also sees the
#   exactly still inputs of Table 1 (trained on noisy velocities alone, it leaves a constant
#   acceleration on a still pile free, and that constant wanders between seeds);
# * the first second (the fall and the impacts) in the training states;
# * each material's error, within and after the first second, weighted by its own scale;
# * snow's training states at rest weighted 20x on top (with the weights above they are under
#   1 % of the loss, and the one-step bias they leave makes a resting snow pile creep);
# * the weights that are validated, chosen, tested and logged: an exponential moving average of
#   the trained ones (decay 0.999 per step);
# * outside training (validation, tests, rollouts) each prediction the mean of the model's on the
#   state and, mirrored back, on its mirror image about the box's centre line (the box and the
#   solver are symmetric; one learned pass is not): two passes per step, training unchanged.
# Validation, checkpoint choice, Table 1 and the rollouts stay on the paper's states (t >= 1 s).
# docs/results.md's runs of it add --trainer.max_steps 30000 and, for the VDGNS,
# --model.encoder_steps 15000 (the encoder held from then on at its weight average).
# Without the snow weight: add --model.rest_weight null; one pass per prediction:
# --model.mirror_average false. The recipe before the quarter of clean states and the average:
# add --ema_decay null --data.noise.clean_fraction 0.
ema_decay: 0.999
data:
  train_first_frame: 0
  noise:
    velocity_std: 2.0e-4
    correct_target: true
    clean_fraction: 0.25
model:
  material_balance: 1.0
  phase_balance: true
  rest_weight: {snow: 20.0}
  mirror_average: true
