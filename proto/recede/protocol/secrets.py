"""Secrets (tokens, passwords) read from a file or an environment variable, one rule for all.

A file keeps a secret out of the process list and the shell history (``docker secret`` mounts
one); the surrounding whitespace (the file's trailing newline) is not part of the secret. The
server (``recede serve --token-file``) and the clients (``--token-file``,
``--zenoh-password-file``) read theirs the same way.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path


def read_secret(path: str | os.PathLike | None, option: str, env: str,
                environ: Mapping[str, str] | None = None) -> str | None:
    """The secret in ``path``, else in ``$env`` (when set and not blank), else None.

    Args:
        path: the file given with ``option``, or None.
        option: the command-line option naming the file, for messages (``--token-file``).
        env: the environment variable read when there is no file.
        environ: where to look for ``env`` (default ``os.environ``).

    Raises:
        ValueError: the file cannot be read or holds only whitespace.
    """
    if path is None:
        value = (os.environ if environ is None else environ).get(env)
        return value.strip() if value is not None and value.strip() else None
    try:
        secret = Path(path).read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{option} {path}: cannot read it: "
                         f"{getattr(e, 'strerror', None) or e}") from None
    if not secret:
        raise ValueError(f"{option} {path}: it is empty")
    return secret
