"""BOP19 scoring with the bundled scorers, in rooms of one job each:

- :mod:`.constants` -- thresholds and error names exactly as the toolkit builds them;
- :mod:`.selection` -- targets -> kept estimates x valid GTs (the pairs to score);
- :mod:`.pose_errors` -- MSSD, MSPD, ADD(-S), ADD, ADI of the pairs (metrics.errors);
- :mod:`.vsd_stage` -- VSD of the pairs: depth renders (cached GT renders), windows, pixel costs;
- :mod:`.parallel` -- the error stage split by image over worker processes;
- :mod:`.scoring` -- normalisation, greedy matching, recalls, the scores dict;
- :mod:`.report` -- ``summary.md``, ``per_object_recall.png``, ``scores_bop19.json``;
- :mod:`.cli` -- ``bop-oneviewall eval``.

The entry point is :func:`bop_toolkit_adapter.evaluate.evaluate`.
"""
