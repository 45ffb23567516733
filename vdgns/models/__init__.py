"""The models. The networks are plain :class:`torch.nn.Module` s (no Lightning, no MLflow):

* :class:`GNS`: encode-process-decode graph network, node/edge features -> accelerations;
* :class:`VideoEncoder`: video ``(B, F, 64, 64, 3)`` -> physical encoding ``P`` ``(B, 4)``;
* :class:`MLP`: the perceptron both are built from;
* :func:`semi_implicit_euler`: the integrator, ``v' = v + a``, ``x' = x + v'``;
* :mod:`~vdgns.models.factored`, :mod:`~vdgns.models.sparse`, :mod:`~vdgns.models.video_sparse`:
  the fast paths of the GNS's processor (factored edge layers, CSR message passing) and of the
  encoder's first layer, equal to the reference layers (equality-tested).

Around them: :mod:`~vdgns.models.simulator`, the LightningModules (:class:`VDGNS`, the one-hot
:class:`Baseline`, both around one GNS) and :mod:`~vdgns.models.rollout`, the rollout loop.
"""

from vdgns.models.gns import GNS, InteractionNetwork, semi_implicit_euler
from vdgns.models.mlp import MLP
from vdgns.models.video import VideoEncoder

__all__ = ["GNS", "MLP", "InteractionNetwork", "VideoEncoder", "semi_implicit_euler"]
