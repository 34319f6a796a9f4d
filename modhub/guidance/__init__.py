"""How a critic steers a diffusion model: training-time Q losses and inference-time strategies."""
