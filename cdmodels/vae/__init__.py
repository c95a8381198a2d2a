"""The multi-token Gaussian VAE: model, training, evaluation (Table 1)."""
