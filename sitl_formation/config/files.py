"""Reading a configuration file a user names: a regular file of bounded size, never a FIFO or a device.

A FIFO would hang its reader forever and /dev/zero would fill its memory, so a scenario's TOML file and a
Zenoh configuration are read (or checked) through :func:`read_config_file` before anything starts: it opens
without blocking, looks at what the path is, and reads at most :data:`MAX_CONFIG_BYTES`. It imports only the
standard library and :mod:`sitl_formation.errors`.
"""

from __future__ import annotations

import errno
import os
import stat

from sitl_formation.errors import ConfigFileError

MAX_CONFIG_BYTES = 1 << 20
"""The largest configuration file read, bytes (a scenario of 250 vehicles is about 60 KB)."""

_KINDS = (
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


def read_config_file(path: str | os.PathLike[str], max_bytes: int = MAX_CONFIG_BYTES) -> bytes:
    """The bytes of the regular file ``path``, at most ``max_bytes`` of them.

    ConfigFileError (a ValueError, one line) if it is a FIFO, a device or a socket, or larger than
    ``max_bytes``; IsADirectoryError for a directory; any other OSError as ``open`` raises it (not found,
    permission denied).
    """
    name = os.fspath(path)
    fd = os.open(name, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)  # a FIFO opens at once instead of hanging
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), name)
        if not stat.S_ISREG(st.st_mode):
            kind = next((k for test, k in _KINDS if test(st.st_mode)), "not a regular file")
            raise ConfigFileError(name, f"is {kind}, not a regular file")
        if st.st_size > max_bytes:
            raise ConfigFileError(name, f"larger than {max_bytes} bytes ({st.st_size})")
        chunks: list[bytes] = []
        size = 0
        while size <= max_bytes:  # a file that grows while read is cut at max_bytes + 1, and refused
            chunk = os.read(fd, max_bytes + 1 - size)
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
        if size > max_bytes:
            raise ConfigFileError(name, f"larger than {max_bytes} bytes")
        return b"".join(chunks)
    finally:
        os.close(fd)
