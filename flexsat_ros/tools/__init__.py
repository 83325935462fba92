"""What users run: the flexsat command, the SIL run, regression, reports, process management."""
