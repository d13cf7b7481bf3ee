"""The object-trajectory diffusion policy: network, noise schedule, data, training and inference."""
