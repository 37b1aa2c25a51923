"""The Zenoh configuration files a run hands its processes: one file, or a ``{sysid}`` pattern of one per process.

Plain file-system checks, used by the scenario's validation and the launcher before any process starts, so
that a missing file is an error naming the field rather than a process that dies at start (or a FIFO one
that hangs it). It imports nothing of Zenoh and of ``sitl_formation`` only :mod:`~sitl_formation.config.files`
and the errors (the scenario imports it; it must import no scenario).
"""

from __future__ import annotations

from collections.abc import Iterable

from sitl_formation.config.files import read_config_file
from sitl_formation.errors import ConfigFileError


def zenoh_config_for(path: str | None, sysid: int) -> str | None:
    """``path`` with every ``{sysid}`` replaced by ``sysid``: one pattern gives each process its own file."""
    return path.replace("{sysid}", str(sysid)) if path else path


def zenoh_config_problem(path: str, sysids: Iterable[int]) -> str | None:
    """Why the Zenoh configuration ``path`` (a ``{sysid}`` pattern or one file) cannot be handed to the
    processes of ``sysids``, in one line (the first file that is missing, a directory, no regular file,
    too large or unreadable), or None when every file it names can be read. Its content is Zenoh's to
    judge, when it opens."""
    if not path.strip():
        return "an empty path"
    seen: set[str] = set()
    for sysid in sysids:
        file = zenoh_config_for(path, sysid) or path
        if file in seen:
            continue
        seen.add(file)
        whose = f" (the file of sysid {sysid})" if "{sysid}" in path else ""
        try:
            read_config_file(file)
        except ConfigFileError as e:
            return f"{file}{whose}: {e.problem}"
        except FileNotFoundError:
            return f"{file}{whose}: not found"
        except IsADirectoryError:
            return f"{file}{whose}: is a directory, not a Zenoh configuration file"
        except OSError as e:
            return f"{file}{whose}: cannot read it ({e.strerror or e})"
    return None
