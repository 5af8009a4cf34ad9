"""Bundled BOP scorers (the official toolkit's definitions, batched in torch).

- :mod:`.symmetries` -- symmetry transformations of a model (discrete + discretised continuous).
- :mod:`.errors` -- per-estimate pose errors: MSSD, MSPD, ADD, ADI (ADD-S), re, te (mm / px / deg).
- :mod:`.vsd` -- Visible Surface Discrepancy from rendered depth.
- :mod:`.matching` -- BOP19 greedy matching of estimates to valid GTs, vectorised over thresholds.
- :mod:`.recall` -- recalls (pooled, per object, per scene), average recall, ADD(-S) AUC.
"""
