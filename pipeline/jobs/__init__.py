"""Whole runs built from the commands: the nightly job, the demo, the benchmark."""
