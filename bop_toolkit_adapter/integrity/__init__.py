"""What makes a run (and an eval) one you can stand behind: ``runlock`` (one run per
``--out``), ``runcache`` (the tolerant ``.jsonl`` cache), ``image_record`` (``ImageRecord``, the
per-image record and its cache layout), ``fingerprint`` (what decides a run's
results), ``outpath`` (the ``--out`` checks), ``interrupt`` (SIGTERM as Ctrl-C), ``skips`` (typed
skip reasons)."""
