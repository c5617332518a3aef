"""Episode store, wrench processing, datasets and datamodules."""
