"""Simulators: ``mini`` (the deterministic mini-splits, BOP and BOP-H3 layouts) and
``detection_sim`` (simulated CNOS-like detections), ``detection_seg`` (proposals segmented from the
real RGB by GrabCut from noisy boxes)."""
