"""Training of the bundled segmentation models (PyTorch, the optional ``train`` extra only)."""
