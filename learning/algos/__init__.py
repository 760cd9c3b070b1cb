"""What a training job runs: one module per algorithm (options, run, resume), listed in
``learning.algos.registry``."""
