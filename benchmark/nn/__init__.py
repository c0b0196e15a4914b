"""Torch building blocks shared by the learned methods: frozen encoders and differentiable losses.

- :mod:`benchmark.nn.encoders`: :func:`~benchmark.nn.encoders.build_encoder` (``vgg16``, ``alexnet``,
  ``efficientnet_lite0``, ``dinov2_vits14`` / ``vitb14`` / ``vitl14``): frozen modules returning feature maps
  at named strides (``"s4"``, ``"s8"``...), weights from ``panoscan weights install NAME``.
- :mod:`benchmark.nn.losses`: ``masked_l1``, ``sobel_edge_loss``, ``frequency_loss`` and ``LPIPSLoss``
  (``alex`` / ``vgg``; the alex one is the benchmark's LPIPS metric, differentiable).

Baselines import these (``from benchmark.nn.losses import LPIPSLoss``); nothing in ``benchmark`` imports a
baseline. This package's ``__init__`` imports nothing: torch is imported by the submodules only.
"""

__all__: list[str] = []
