"""Env-side tools shared by every algorithm: vectorisation, the critic's wrapper, symmetry, evaluation, callbacks."""
