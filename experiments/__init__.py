"""What users run: the paper's experiment, sweeps, figures (see ``experiments.cli``)."""
