"""What every layer shares, and nothing else: the project's conventions (image orientation, camera order,
proprio and action layout, seed ranges) and file helpers (atomic writes, digests, figures). It imports
nothing of the project."""
