"""Training utilities (filled in by a later issue); the only package that may import torch.

``training`` is a generic top-level name: import from it explicitly.
"""
