"""Training the world model: VAE, windows of cached latents, the diffusion trainer, recipes."""
