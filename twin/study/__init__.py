"""Studies: base scenarios x cases x a grid of overrides x seeds, run in parallel, resumable.

- :mod:`twin.study.spec`: the study file (validated by the scenario engine), its cells, runs
  and jobs;
- :mod:`twin.study.runner`: running the jobs (a local process pool, Ray, Ray Client), storing
  each run as it finishes, resuming; one driver per output directory (its lock), and one line
  when an output cannot be written (a full disk);
- :mod:`twin.study.report`: ``results.csv``, ``cells.csv``, ``report.md`` and the figures.
"""

from twin.study.report import (
    cell_stats,
    collect_rows,
    read_results,
    results_columns,
    wilson,
    write_report,
    write_results,
)
from twin.study.runner import (
    LOCK_NAME,
    RECORDING_TASKS_PER_WORKER,
    STUDY_OUTPUTS,
    DirectoryBusy,
    DirLock,
    RayMissing,
    StudyOutcome,
    StudyStorageError,
    check_ray_address,
    lock_out,
    prepare_out,
    run_job,
    run_study,
    store,
)
from twin.study.spec import (
    CASE_KEY,
    DEFAULT_FIRST_SEED,
    MAX_CELLS,
    MAX_RUNS,
    MAX_SEEDS,
    TIMING_COLUMNS,
    Job,
    Reference,
    Study,
    cell_text,
    load_study,
)

__all__ = [
    "CASE_KEY",
    "DEFAULT_FIRST_SEED",
    "LOCK_NAME",
    "MAX_CELLS",
    "MAX_RUNS",
    "MAX_SEEDS",
    "RECORDING_TASKS_PER_WORKER",
    "STUDY_OUTPUTS",
    "TIMING_COLUMNS",
    "DirLock",
    "DirectoryBusy",
    "Job",
    "RayMissing",
    "Reference",
    "Study",
    "StudyOutcome",
    "StudyStorageError",
    "cell_stats",
    "cell_text",
    "check_ray_address",
    "collect_rows",
    "load_study",
    "lock_out",
    "prepare_out",
    "read_results",
    "results_columns",
    "run_job",
    "run_study",
    "store",
    "wilson",
    "write_report",
    "write_results",
]
