"""The run harness (RL-Zoo style): command line, configs and schema, method registry, training, run files."""
