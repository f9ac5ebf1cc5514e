"""ARAP, perceptual, silhouette and temporal regularizers (issue "Test-time refinement"): not built yet."""
