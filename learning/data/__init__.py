"""Demonstrations and their files: ``loading`` (the entry point: load any format, save the
canonical .npz), the readers (``npz``, ``hdf5``, ``jsonl``, ``detect``; shared checks in ``formats``)
and ``quality`` (statistics and warnings).
"""
