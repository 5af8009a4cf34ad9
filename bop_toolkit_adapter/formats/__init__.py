"""Readers and formats: a BOP dataset root (``dataset``, ``dataset_catalog``, ``models``,
``bop_files``, ``checks``), detection files (``detections``, ``rle``) and the CSV submission
(``submission``: writer, reader, checker). Every read error names the file and the field."""
