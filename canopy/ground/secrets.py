"""The ground station's secrets: the broker password and the command token.

A secret is never a command-line argument (it would show in `ps` and in shell history). It comes
from a file named by an option, which must be readable by its owner only (mode 0600 or stricter:
a token others can read lets them fly the vehicle), or else from an environment variable.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from canopy.errors import UsageError

PASSWORD_ENV = "CANOPY_MQTT_PASSWORD"
TOKEN_ENV = "CANOPY_COMMAND_TOKEN"  # the same name the vehicle file uses by default


def read_secret_file(path: Path, option: str) -> str:
    """The stripped contents of `path`; UsageError naming `option` if it is unsafe, unreadable or empty."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError as exc:
        raise UsageError(f"{option} {path}: cannot read it: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise UsageError(f"{option} {path}: not a regular file")
    if st.st_mode & 0o077:
        raise UsageError(
            f"{option} {path}: readable by group or others (mode {stat.S_IMODE(st.st_mode):04o}); "
            f"make it the owner's only: chmod 600 {path}"
        )
    try:
        value = path.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as exc:
        why = getattr(exc, "strerror", None) or exc
        raise UsageError(f"{option} {path}: cannot read it: {why}") from None
    if not value:
        raise UsageError(f"{option} {path}: is empty")
    return value


def secret(file: Path | None, option: str, env: str) -> str | None:
    """The secret from `file` (given with `option`), else from the environment variable `env`, else None."""
    if file is not None:
        return read_secret_file(file, option)
    value = os.environ.get(env, "").strip()
    return value or None
