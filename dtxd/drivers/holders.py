"""Which processes hold a device file or listen on a TCP port (Linux /proc), to name them in an error."""

from __future__ import annotations

import os
from pathlib import Path

PROC = Path("/proc")


def _command(pid: int) -> str:
    """The process's command line, or its name; '?' once it is gone."""
    try:
        raw = (PROC / str(pid) / "cmdline").read_bytes()
    except OSError:
        return "?"
    words = raw.rstrip(b"\0").split(b"\0")
    return " ".join(" ".join(w.decode(errors="replace") for w in words).split())[:120] or "?"


def _open_by(targets: set[str]) -> list[tuple[int, str]]:
    """(pid, command) of every other process with one of `targets` (readlink of an fd) open."""
    found = []
    for entry in PROC.iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():  # this one's own failed open is not a holder
            continue
        if _links(entry / "fd") & targets:
            found.append((int(entry.name), _command(int(entry.name))))
    return sorted(found)


def _links(fds: Path) -> set[str]:
    """What a process's open file descriptors point to; those that close meanwhile are left out."""
    try:
        entries = list(fds.iterdir())
    except OSError:  # the process is gone, or not ours to read
        return set()
    links = set()
    for fd in entries:
        try:
            links.add(os.readlink(fd))
        except OSError:
            continue
    return links


def of_path(path: str | Path) -> list[tuple[int, str]]:
    """The processes that have the file (a serial device: its real path, links followed) open."""
    return _open_by({str(Path(path).resolve())})


def of_tcp_port(port: int) -> list[tuple[int, str]]:
    """The processes with a socket listening on TCP `port` (IPv4 or IPv6)."""
    inodes = set()
    for table in ("tcp", "tcp6"):
        try:
            lines = (PROC / "net" / table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            local, state, inode = fields[1], fields[3], fields[9]
            if state == "0A" and int(local.rsplit(":", 1)[1], 16) == port:  # 0A: LISTEN
                inodes.add(f"socket:[{inode}]")
    return _open_by(inodes) if inodes else []


def named(holders: list[tuple[int, str]]) -> str:
    """'pid 123 (cmd), ...' or '' when none could be found (another user's process, or none)."""
    return ", ".join(f"pid {pid} ({cmd})" for pid, cmd in holders)


def is_dtxd(command: str) -> bool:
    """Whether a command line is a dtxd's (its entry point, or `python -m dtxd.cli`)."""
    return any(word == "dtxd.cli" or Path(word).name == "dtxd" for word in command.split())
