# A training recipe for rollouts that stay physical (docs/results.md, "A tenth of the noise,
# every target corrected"), for either model:
#   python -m vdgns.fit --model vdgns --config conf/rollout_recipe.yaml
#   python -m vdgns.fit --model baseline --config conf/rollout_recipe.yaml
# Four changes to the paper's recipe (conf/fit/default.yaml keeps the paper's):
# * a tenth of the paper's velocity noise, the same for every material, and targets corrected
#   for it (a_t - n_t: the model learns to undo the noise, so a pile that starts to drift is
#   pushed back; with clean targets it learns to ignore small velocities);
# * the first second (the fall and the impacts) in the training states;
# * each material's error, within and after the first second, weighted by its own scale.
# Validation, checkpoint choice, Table 1 and the rollouts stay on the paper's states (t >= 1 s).
data:
  train_first_frame: 0
  noise:
    velocity_std: 2.0e-4
    correct_target: true
model:
  material_balance: 1.0
  phase_balance: true
