"""The platform's API token: from the environment or a file only its owner can read.

Never from the command line (it would sit in the shell's history and every process listing) and
never into a log, the audit file or an error message: the token carries full permission on the
workspace and does not expire.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

TOKEN_ENV = "PROLIFIC_API_TOKEN"


class TokenProblem(ValueError):
    """No usable token (one line saying why; never the token)."""


def read_token(token_file: Path | None, environ: dict[str, str] | None = None) -> str:
    """The token from ``token_file`` if given (a regular file owned by this user that nobody
    else may read or write: mode 600 or 400), else from ``$PROLIFIC_API_TOKEN``."""
    env = os.environ if environ is None else environ
    if token_file is None:
        token = env.get(TOKEN_ENV, "").strip()
        if not token:
            raise TokenProblem(
                f"no API token: set {TOKEN_ENV} or give --token-file (a file only you can read)"
            )
        return _checked(token, TOKEN_ENV)
    try:
        # Opened first, then checked through the descriptor: the file checked is the file read.
        fd = os.open(token_file, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError as e:
        raise TokenProblem(f"{token_file}: cannot be read ({e.strerror})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise TokenProblem(f"{token_file}: not a regular file")
        if st.st_uid != os.getuid():
            raise TokenProblem(f"{token_file}: not owned by you")
        if st.st_mode & 0o077:
            raise TokenProblem(
                f"{token_file}: readable or writable by others (mode {st.st_mode & 0o777:o}); "
                f"chmod 600 {token_file}"
            )
        with os.fdopen(fd, "rb", closefd=False) as f:
            raw = f.read(4096)
    finally:
        os.close(fd)
    try:
        token = raw.decode("ascii").strip()
    except UnicodeDecodeError:
        raise TokenProblem(f"{token_file}: not a token (not ASCII)") from None
    return _checked(token, str(token_file))


def _checked(token: str, source: str) -> str:
    if not token or any(c.isspace() or not c.isprintable() for c in token) or len(token) > 512:
        raise TokenProblem(f"{source}: not a token (one line of printable characters)")
    return token
