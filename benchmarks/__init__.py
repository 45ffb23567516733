"""Benchmarks (``make bench``), outside the installed package; run from the repository root.

* ``python -m benchmarks.learner``: graph build, training steps against their matmul floor,
  rollouts, the evaluation (``make bench``);
* ``python -m benchmarks.generation``: the data generator (``make bench-data``);
* ``python -m benchmarks.gpu``: the GPU check (``make bench-gpu``);
* ``python -m benchmarks.checksums``: what the data integrity checks cost;
* :mod:`benchmarks.flops`: the matmul FLOPs of the models, the floor the timings are set against.
"""
