"""t2s training and evaluation: VQ-VAE, TouchCNN, touch encoder, diffusion, fusion, policy."""

__version__ = "0.1.0"
