"""Lightning: the Stage-1 VAE and Stage-2 policy LightningModules and their data modules."""
