"""The single-step diffusion teacher: model, encoders, denoiser, scaffolds, data, training,
evaluation, Table 2, completion."""
