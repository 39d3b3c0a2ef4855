"""Per-object store stages that run a trained model: `charts` (TouchCNN) and `encode` (VQ-VAE).

They are `t2s-data` commands and pipeline step kinds registered through this package's entry points
(pyproject.toml, groups ``t2s.stages`` and ``t2s.steps``), exactly as a user's plugin would be.
"""
