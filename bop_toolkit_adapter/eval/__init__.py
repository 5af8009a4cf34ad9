"""BOP19 scoring with the bundled scorers, in rooms of one job each:

- :mod:`.constants` -- thresholds and error names exactly as the toolkit builds them;
- :mod:`.selection` -- targets -> kept estimates x valid GTs (the pairs to score);
- :mod:`.pose_errors` -- MSSD, MSPD, ADD(-S), ADD, ADI of the pairs (metrics.errors);
- :mod:`.vsd_stage` -- VSD of the pairs: depth renders (cached GT renders), windows, pixel costs;
- :mod:`.parallel` -- the error stage split by image over worker processes;
- :mod:`.scoring` -- normalisation, greedy matching, recalls, the scores dict;
- :mod:`.report` -- ``summary.md``, ``per_object_recall.png``, ``scores_bop19.json``;
- :mod:`.cli` -- ``bop-oneviewall eval``;
- :mod:`.api` -- the entry point: :func:`evaluate`, the outputs, the ``eval`` command's parser;
- :mod:`.bop24` -- the BOP 2024 6D-detection mAP (``eval --task bop24``);
- :mod:`.driver` -- ``make eval``: check the inputs, run, score, overlays, ``eval.md``;
- :mod:`.overlays` -- overlay images of the estimates.
- :mod:`.all_datasets` -- ``bop-oneviewall eval-all``: every dataset run and scored, one table.

The entry point is :func:`bop_toolkit_adapter.eval.api.evaluate`.
"""
