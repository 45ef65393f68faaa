"""``lerobot-fbwm-bench``: the paper's evidence in simulation (OOD success, latent-MSE, ablations)."""
