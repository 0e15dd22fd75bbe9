"""What a process costs, read from Linux's ``/proc`` (and ``getrusage``): resident memory and CPU time, of this
process or of another one (a benchmark's server, a soaked replica) by pid. Every reader returns None (or 0.0, the
``*_mb`` helpers) where the file is unavailable: another OS, or a process that has ended."""

from __future__ import annotations

import os
import resource


def proc_status_mib(pid: int | str, key: str) -> float | None:
    """A memory field of ``/proc/<pid>/status`` (``VmRSS``, ``VmHWM``, ...) in MiB; None where unavailable."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None


def current_rss_mb(pid: int | str = "self") -> float:
    """Resident memory now (MiB) of a process; 0 where unavailable."""
    return proc_status_mib(pid, "VmRSS") or 0.0


def peak_rss_mb() -> float:
    """This process's peak resident memory so far (MiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def proc_cpu_s(pid: int | str) -> float:
    """User + system CPU seconds of a process (all its threads) from ``/proc/<pid>/stat``; 0 where unavailable."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()  # after the command name, which may hold spaces
        # fields[0] is the state (field 3 of proc(5)); utime and stime are fields 14 and 15
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return 0.0
