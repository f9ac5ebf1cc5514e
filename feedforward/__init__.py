"""The feed-forward Motion 3-to-4 network (docs/network.md).

- :mod:`feedforward.model`: the network (shape encoder, per-frame image encoder, alternating global/frame
  attention, cross-attention decoder) and its :class:`~feedforward.model.NetworkConfig`.
- :mod:`feedforward.predict`: inference from a video and a reference mesh, in windows; the shipped checkpoints.
- :mod:`feedforward.train` (``mesh4d-train``), :mod:`feedforward.ablate` (``mesh4d-ablate``): training and ablations.
- :mod:`feedforward.checkpoint`: safetensors checkpoints; :mod:`feedforward.dinov2`: a frozen DINOv2 from local weights.
- :mod:`feedforward.data`: the synthetic 4D training data; :mod:`feedforward.metrics`: the benchmark's metrics.
"""
