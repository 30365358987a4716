"""The learning side: the worker, its supervisor and wake pipe, the promotion gate, the learning
monitor an API process reads, re-embedding and pipeline upgrades."""
