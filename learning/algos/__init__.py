"""What a job runs: ``bc`` (``train_bc``), ``bco`` (``train_bco``), ``dagger`` (``train_dagger``)."""
