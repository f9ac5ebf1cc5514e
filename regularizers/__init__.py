"""The refinement's losses and regularisers, pure torch (docs/refinement.md, "What is optimised").

- :mod:`regularizers.arap`: ARAP energy with cotangent weights and Procrustes-fitted ("ARAP rotation") rotations.
- :mod:`regularizers.perceptual`: an LPIPS-form perceptual distance with a pluggable backbone.
- :mod:`regularizers.losses`: silhouette, pixel and SSIM losses; velocity, acceleration and Laplacian
  smoothness; deviation from the feed-forward prior; the projected-silhouette chamfer.
"""
