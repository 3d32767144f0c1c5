"""The run folder: what a fitted method leaves on disk (config.json and checkpoints)."""

from xavatar.run.folder import (
    RUN_FORMAT,
    BodySpec,
    RunRecord,
    build_body,
    load_checkpoint,
    prepare_run_dir,
    read_run_record,
    save_checkpoint,
    write_run_record,
)

__all__ = [
    "RUN_FORMAT",
    "BodySpec",
    "RunRecord",
    "build_body",
    "load_checkpoint",
    "prepare_run_dir",
    "read_run_record",
    "save_checkpoint",
    "write_run_record",
]
