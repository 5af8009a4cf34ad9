"""Everything that knows the BOP benchmark: dataset and detection readers, references from
BOP scenes, the run over test targets, CSV submissions, bundled scorers, the eval driver and
the mini-split generator. Units: BOP's (mm, pixels)."""
