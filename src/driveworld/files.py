"""File-system facts the writers share: the umask, temporary names, atomic writes and the sweep of temporaries
that a killed run left behind.

Every file or folder driveworld writes into a dataset or a run is first written under a temporary sibling name
(:func:`temp_sibling`: ``.driveworld-tmp-<pid>-<8 hex>-<final name>``), fsynced and renamed over its final name,
so a reader sees the old file or the complete new one. A ``SIGKILL`` (or a power cut) cannot run the ``finally``
that removes the temporary, so the next command writing into the same folder removes the ones whose process is
gone (:func:`sweep_temps`) and says so in one line (:func:`report_sweep`). Only names of this form are touched,
and only where their pid no longer runs: a concurrent driveworld's temporaries stay.
"""

from __future__ import annotations

import os
import re
import secrets
import shutil
import sys
from pathlib import Path

TEMP_PREFIX = ".driveworld-tmp-"
# TEMP_PREFIX, then "old-" for an original moved aside while its replacement is renamed in, the writer's pid, a
# random tag (two temporaries of one process never collide), and the final name (cut to keep within NAME_MAX).
_TEMP_NAME = re.compile(r"^\.driveworld-tmp-(old-)?(\d+)-[0-9a-f]{8}-(.+)$")
_NAME_KEEP = 150


def umask() -> int:
    """The process's umask, read without changing it where Linux says it (/proc), else set and put back. Files made
    with mkstemp / mkdtemp (mode 0600 / 0700) are chmodded to the user's umask with it, as open() would create them."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def temp_sibling(path: Path | str, old: bool = False) -> Path:
    """A fresh temporary name beside ``path``: ``.driveworld-tmp-<pid>-<tag>-<name>`` (``old=True``:
    ``.driveworld-tmp-old-<pid>-<tag>-<name>``, the original ``path`` moved aside during a replacement). A
    sibling, so the final rename stays on one file system and is atomic."""
    path = Path(path)
    kind = "old-" if old else ""
    return path.with_name(f"{TEMP_PREFIX}{kind}{os.getpid()}-{secrets.token_hex(4)}-{path.name[:_NAME_KEEP]}")


def fsync_dir(directory: Path) -> None:
    """fsync a directory so that a rename inside it survives a crash (a no-op where directories cannot be opened)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path | str, data: bytes) -> Path:
    """Write ``data`` to ``path`` so that readers see the old file or the complete new one: a temporary sibling
    (:func:`temp_sibling`, created as ``open`` creates files: 0o666 less the umask), flushed, fsynced and renamed
    over ``path``. A failed write (disk full, ...) removes the temporary and leaves ``path`` as it was."""
    path = Path(path)
    tmp = temp_sibling(path)
    try:
        with open(tmp, "xb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    fsync_dir(path.parent)
    return path


def atomic_write_all(files: dict[Path, bytes]) -> None:
    """Write several files that belong together (a file and its sidecar): every one to its temporary first, and
    only when all are written, each renamed into place. A failed write leaves every target as it was."""
    temps: list[tuple[Path, Path]] = []
    try:
        for path, data in files.items():
            tmp = temp_sibling(path)
            temps.append((tmp, Path(path)))
            with open(tmp, "xb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        for tmp, path in temps:
            os.replace(tmp, path)
    finally:
        for tmp, _ in temps:
            tmp.unlink(missing_ok=True)
    for directory in {path.parent for _, path in temps}:
        fsync_dir(directory)


def _running(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # EPERM: another user's live process
        return True
    return True


def sweep_temps(directory: Path | str) -> list[str]:
    """Remove the temporaries (:func:`temp_sibling` names) in ``directory`` whose writer's pid no longer runs,
    and return one phrase per entry. An original moved aside (``old-``) whose final name is gone is renamed back
    instead: the kill came between the two renames of a replacement. Nothing else is touched; a missing or
    unreadable ``directory`` has nothing to sweep."""
    directory = Path(directory)
    try:
        entries = sorted(directory.iterdir())
    except OSError:
        return []
    done = []
    for entry in entries:
        match = _TEMP_NAME.match(entry.name)
        if match is None or _running(int(match.group(2))):
            continue
        target = directory / match.group(3)
        try:
            if match.group(1) and not os.path.lexists(target) and len(match.group(3)) < _NAME_KEEP:
                os.rename(entry, target)
                done.append(f"restored {target.name} from {entry.name}")
                continue
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
        except OSError:
            continue  # another process swept it first, or it is not ours to remove: leave it
        done.append(f"removed {entry.name}")
    return done


def report_sweep(directory: Path | str, command: str) -> list[str]:
    """:func:`sweep_temps` ``directory`` and print what it did as one line on stderr (nothing when clean)."""
    done = sweep_temps(directory)
    if done:
        print(f"driveworld {command}: {len(done)} temporary file(s) left in {directory} by an interrupted "
              f"driveworld process: {'; '.join(done)}", file=sys.stderr)
    return done
