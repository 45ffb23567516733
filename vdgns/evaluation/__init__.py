"""Evaluation: the paper's studies, their metrics, figures and the callbacks that log them.

* :mod:`~vdgns.evaluation.studies`: one-step MSE, rollouts, noise, latent space, silhouettes,
  the probe of P, linearity and the friction sweep (a model and a data module in, numbers out);
* :mod:`~vdgns.evaluation.metrics`: errors, intervals, W1, tables;
* :mod:`~vdgns.evaluation.plots`: the figures and animations;
* :mod:`~vdgns.evaluation.callbacks`: Lightning callbacks that run the studies and log them to MLflow.
"""
