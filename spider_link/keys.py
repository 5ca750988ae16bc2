"""MAVLink 2 signing keys in files: 32-byte secrets written as 64 hex characters."""

from __future__ import annotations

import os
import pathlib
import secrets
import stat

__all__ = ["KeyFileError", "load_key", "write_key", "parse_key"]


class KeyFileError(ValueError):
    """A key file is missing, unreadable or not 64 hex characters; the message says which."""


def parse_key(text: str, source: str = "key") -> bytes:
    """Parse 64 hex characters (surrounding whitespace allowed) into a 32-byte secret.

    Parameters
    ----------
    text : str
        The key text.
    source : str
        Where it came from, for error messages.

    Returns
    -------
    bytes
        The 32-byte secret.

    Raises
    ------
    KeyFileError
        Wrong length or non-hex characters.
    """
    s = text.strip()
    if len(s) != 64:
        raise KeyFileError(f"{source}: expected 64 hex characters (a 32-byte key), "
                           f"found {len(s)} characters")
    try:
        key = bytes.fromhex(s)
    except ValueError:
        raise KeyFileError(f"{source}: not a hex string (only 0-9, a-f allowed)") from None
    if key == bytes(32):
        raise KeyFileError(f"{source}: the all-zero key is not a secret")
    return key


def load_key(path) -> bytes:
    """Read a signing key file (64 hex characters, one line).

    Parameters
    ----------
    path : str or os.PathLike
        Key file.

    Returns
    -------
    bytes
        The 32-byte secret.

    Raises
    ------
    KeyFileError
        The file is missing, unreadable, or does not hold exactly 64 hex characters.
    """
    p = pathlib.Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise KeyFileError(f"key file {str(p)!r} does not exist") from None
    except IsADirectoryError:
        raise KeyFileError(f"key file {str(p)!r} is a directory") from None
    except OSError as exc:
        raise KeyFileError(f"key file {str(p)!r} cannot be read: {exc.strerror}") from None
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        raise KeyFileError(f"key file {str(p)!r}: not text (expected 64 hex characters)"
                           ) from None
    return parse_key(text, f"key file {str(p)!r}")


def write_key(path, key: bytes | None = None) -> bytes:
    """Write a (new random, unless given) key to ``path`` readable by its owner only.

    Parameters
    ----------
    path : str or os.PathLike
        Destination; an existing file is refused.
    key : bytes, optional
        32 bytes; default :func:`secrets.token_bytes`.

    Returns
    -------
    bytes
        The key written.
    """
    key = secrets.token_bytes(32) if key is None else bytes(key)
    if len(key) != 32:
        raise KeyFileError(f"key must be 32 bytes, got {len(key)}")
    fd = os.open(os.fspath(path), os.O_WRONLY | os.O_CREAT | os.O_EXCL,
                 stat.S_IRUSR | stat.S_IWUSR)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    return key
