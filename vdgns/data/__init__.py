"""Data: the HDF5 contract, the samples, their graph features.

* :mod:`~vdgns.data.schema`: the files ``make data`` writes and every reader checks;
* :mod:`~vdgns.data.dataset`: :class:`StateDataset` (a split's states, each paired with a video of
  its material) and :class:`PairedSampler` (the pairing, seeded per epoch);
* :mod:`~vdgns.data.datamodule`: :class:`VideoStateDataModule`, the loaders and the graphs;
* :mod:`~vdgns.data.appearance`: re-rendered training videos (random look, same physics);
* :mod:`~vdgns.data.features`: node and edge features, noise, normalisation (:class:`Stats`);
* :mod:`~vdgns.data.neighbors`: the radius graph;
* :mod:`~vdgns.data.statistics`: the normalisation statistics ``make data`` records.
"""
