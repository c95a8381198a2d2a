"""cdmodels: point-cloud VAE and single-step diffusion teacher for LiDAR scene completion."""

__version__ = "0.1.0"
