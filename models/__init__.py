"""den3d learning core: views -> frozen backbone -> dynamically expandable head.

This package knows nothing about HTTP or SQL (see ``../shared/docs/style.md``): the service hands
it bytes and arrays, and gets tensors, probabilities and serialised heads back.
"""
