"""Where a run's keys come from, and the private file through which its own tools find the sim key.

A process of a flight derives every key it uses from the fleet key (``--key-file``, else
``$SITL_FORMATION_KEY``; ``run`` makes a random one when neither is given and hands it to its children in
their environment) with :func:`~sitl_formation.messages.signing.run_key`. The launcher also writes the
run's *sim* key (never the fleet key) to ``RUN_ID.key`` beside the run's registry entry: created 0600 and
exclusively, in a directory it makes 0700, removed at the end of the flight. ``sitl-formation link`` and
``monitor``, run as the same user, read it there (:func:`client_sim_key`), and refuse a key file that is
not a regular file owned by the user and closed to everyone else.

Imports only the standard library and :mod:`.messages.signing`; nothing of transports or processes.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from sitl_formation.messages.signing import KEY_LEN, PURPOSE_SIM, key_from_env, parse_key, run_key

KEY_ENV = "SITL_FORMATION_KEY"


def sim_key_path(runs_dir: Path, run_id: str) -> Path:
    """The file holding run ``run_id``'s sim key."""
    return runs_dir / f"{run_id}.key"


def private_dir(path: Path) -> None:
    """Make ``path`` (and its parents) and close it to everyone but its owner (0700), if it is ours."""
    path.mkdir(parents=True, exist_ok=True, mode=0o700)
    st = path.stat()
    if st.st_uid == os.getuid() and stat.S_IMODE(st.st_mode) & 0o077:
        os.chmod(path, 0o700)


def write_key_file(path: Path, key: bytes) -> None:
    """Write ``key`` (hex) to a new file ``path``, mode 0600, in a 0700 directory; OSError if it exists."""
    private_dir(path.parent)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    try:
        os.write(fd, key.hex().encode() + b"\n")
    finally:
        os.close(fd)


def read_key_file(path: Path) -> bytes | None:
    """The key in ``path``; None if there is no such file; ValueError (one line) for a file that is not a
    regular file of this user's, closed to group and others, or holds no key."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    except OSError as e:
        raise ValueError(f"key file {path}: cannot read it ({e.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"key file {path}: not a regular file")
    if st.st_uid != os.getuid():
        raise ValueError(f"key file {path}: owned by uid {st.st_uid}, not by this user")
    if stat.S_IMODE(st.st_mode) & 0o077:
        raise ValueError(f"key file {path}: readable or writable by others (mode {stat.S_IMODE(st.st_mode):o})")
    try:
        with open(path, "rb") as f:
            data = f.read(4 * KEY_LEN)
    except OSError as e:
        raise ValueError(f"key file {path}: cannot read it ({e.strerror})") from None
    return parse_key(data, f"key file {path}")


def client_sim_key(runs_dir: Path, run_id: str) -> bytes | None:
    """The sim key a tool uses to talk to run ``run_id``: the run's key file, else derived from
    ``$SITL_FORMATION_KEY``, else None (the tool's messages will be refused by a sealed flight)."""
    key = read_key_file(sim_key_path(runs_dir, run_id))
    if key is not None:
        return key
    if os.environ.get(KEY_ENV):
        return run_key(key_from_env(KEY_ENV), run_id, PURPOSE_SIM)
    return None
