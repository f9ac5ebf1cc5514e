"""Test-time refinement and the ``refine`` command (docs/refinement.md).

- :mod:`refine.optimize`: :class:`~refine.optimize.Refiner` and :class:`~refine.optimize.RefineConfig`, the
  inverse-rendering optimisation; :mod:`refine.graph`: the deformation graph it optimises.
- :mod:`refine.pipeline`: the command's job as a Python API; :mod:`refine.cli`: the ``refine`` command.
- :mod:`refine.align`: similarity alignment of the mesh to frame 0; :mod:`refine.masks`: foreground masks for
  real footage; :mod:`refine.inflate`: a reference mesh from frame 0 when none is given.
- :mod:`refine.benchmark`: ``mesh4d-benchmark``, the benchmark every quality claim is measured on.
"""
