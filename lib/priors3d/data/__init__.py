"""Data records and files. :mod:`.sample`: the committed sample in ``data_small/``."""
