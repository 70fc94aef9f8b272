"""The two failures the CLI distinguishes: bad input (exit 2) and a job that failed (exit 1)."""

from pathlib import Path


class UsageError(Exception):
    """Bad usage or bad input: printed without a traceback, exit code 2. Name what was wrong."""


class JobFailed(Exception):
    """The job ran but failed (a collision, a count that could not be made): exit code 1."""


def check_output_file(path: Path, option: str) -> None:
    """Refuse an output file that cannot be written, before any work is done."""
    path = Path(path)
    if path.is_dir():
        raise UsageError(f"{option} {path}: is a directory; expected a file name")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise UsageError(f"{option} {path}: its folder {parent} does not exist")


def check_output_dir(path: Path, option: str) -> None:
    """Refuse an output folder that names an existing file, before any work is done."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UsageError(f"{option} {path}: is a file; expected a folder")
