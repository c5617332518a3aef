"""Plain nn.Modules (no Lightning): the Force-VAE, history encoders, the pi0.5 backbone."""
