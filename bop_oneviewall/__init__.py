"""OneViewAll: model-free 6D object pose estimation from a single RGB-D reference view.

The method of Y. Luo, Y. Gong, Y. Gao, J. Zhao, X. Zhang, H. Liu, "OneViewAll: Model-Free
Single-View 6D Pose Estimation via Projection-based Alignment" ("the paper" in this package's
docstrings and comments; the authors' code: https://github.com/tilaba/OneViewAll).

This package holds the method only (geometry, hypotheses, projection, refinement, scoring,
networks, training, the pipeline) and knows nothing of BOP file formats; those live in
:mod:`bop_toolkit_adapter` (which imports this package, never the other way round). The rooms and
the way of one detection through them: docs/ARCHITECTURE.md; the interfaces: docs/CONTRACTS.md.
Entry point on your own arrays: :class:`bop_oneviewall.pipeline.OneViewAll`.

Units: millimetres for all lengths (points, translations, depth) unless a name says ``_m``;
poses are object-to-camera (``R`` 3x3, ``t`` in mm), as in BOP.
"""

__version__ = "0.1.0"
