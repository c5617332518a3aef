"""Rolling out a Stage-2 checkpoint with the paper's protocol (runner), during and after training, and the
reports of its results: Table 1 and its siblings (table), make run's report, wandb logging, statistics."""
