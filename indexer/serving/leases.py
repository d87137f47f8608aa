"""Who holds a lease among the processes sharing one database: the holder's name, and whether a
named holder is a process of this host that has ended (its lease can then be taken at once
instead of waiting for it to run out). Bulk jobs (`enrollment_jobs`) and the model upgrade
(`model_switch`) are leased under these names."""

from __future__ import annotations

import os
import secrets
import socket


def process_name() -> str:
    """This process among those sharing the database: host, pid and a random tag (pids repeat)."""
    return f"{socket.gethostname()[:100]}:{os.getpid()}:{secrets.token_hex(4)}"


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def holder_gone_here(owner: str | None) -> bool:
    """True when `owner` (a `process_name`) is a process of this host that no longer runs. A pid
    now reused by another process counts as alive: that lease then runs out as usual."""
    host, _, rest = (owner or "").partition(":")
    pid = rest.partition(":")[0]
    return bool(owner) and host == socket.gethostname()[:100] and pid.isdigit() and not pid_alive(int(pid))
