run:
  dir: outputs/${name}/${now:%Y-%m-%d_%H-%M-%S}
sweep:
  # one folder for the whole sweep: not ${name}, which differs between the jobs of one sweep (each job would
  # land in its own folder, and the tables and the wandb group would not see the sweep whole)
  dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
  # A job's folder is named after its overrides (made filesystem-safe, e.g. "+experiment=paper-fm_vla,task=cups"),
  # not its index, so re-running a sweep finds each job's old folder: with hydra.sweep.dir=<old sweep dir>, jobs
  # that left <job>/DONE are skipped and failed/unfinished ones re-run (fmvla/sweep.py).
  subdir: ${fmvla.job_dir:${hydra.job.override_dirname},${hydra.job.num}}
job:
  chdir: false
  config:
    override_dirname:
      # keys that change how a job runs, not what it learns: leaving them out of the folder name lets a sweep be
      # resumed with other values. Never sweep one of them (its jobs would share one folder).
      exclude_keys:
        - data.num_workers
        - trainer.enable_progress_bar
        - trainer.log_every_n_steps
        - logger
callbacks:
  # every multirun ends by writing the paper's tables (table1.md/.csv/.tex, token ablation) into its sweep dir;
  # a sweep with nothing to aggregate (no <job>/eval/metrics.json) only prints a note
  write_tables:
    _target_: fmvla.eval.table.WriteTablesOnMultirunEnd
  # then list the FAILED jobs with their error lines; train.py exits 1 when there are any
  report_failed:
    _target_: fmvla.sweep.ReportFailedJobsOnMultirunEnd
