"""Small file helpers shared by the package: atomic writes (a reader never sees a partial file) and the one
conversion of results (numpy / torch values, paths) to JSON."""

from __future__ import annotations

import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterable

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "atomic_write_jsonl",
    "atomic_torch_save",
    "cut_torn_tail",
    "open_append",
    "to_jsonable",
    "FolderLock",
]


def atomic_write_bytes(data: bytes, path: str | Path, durable: bool = True) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and ``os.replace``.

    The file is fsync'ed before the rename; with ``durable`` the folder is fsync'ed after it as well, so the
    rename itself survives a crash. On any error the temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    if durable:
        try:
            dfd = os.open(path.parent, os.O_RDONLY)
        except OSError:  # pragma: no cover - platforms without directory fds
            return path
        try:
            os.fsync(dfd)
        except OSError:  # pragma: no cover
            pass
        finally:
            os.close(dfd)
    return path


def atomic_write_text(text: str, path: str | Path, durable: bool = True) -> Path:
    """:func:`atomic_write_bytes` of ``text`` encoded as UTF-8."""
    return atomic_write_bytes(text.encode("utf-8"), path, durable=durable)


def atomic_write_json(obj: Any, path: str | Path, indent: int | None = 2, trailing_newline: bool = False) -> Path:
    """``obj`` (dicts / lists / numpy / torch values, see :func:`to_jsonable`) as JSON, written atomically."""
    text = json.dumps(to_jsonable(obj), indent=indent)
    return atomic_write_text(text + ("\n" if trailing_newline else ""), path)


def atomic_write_jsonl(records: Iterable[Any], path: str | Path) -> Path:
    """One JSON line per record (:func:`to_jsonable`), the whole file written atomically."""
    return atomic_write_text("".join(json.dumps(to_jsonable(r)) + "\n" for r in records), path)


def atomic_torch_save(obj: Any, path: str | Path) -> Path:
    """``torch.save(obj, path)`` through :func:`atomic_write_bytes` (crash-safe)."""
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return atomic_write_bytes(buf.getvalue(), path)


def cut_torn_tail(path: str | Path) -> int:
    """Cut a torn last line (a kill mid-write: the file does not end with a newline) off a line-based file, so the
    next append starts a line of its own instead of gluing its record to the torn one. Returns the bytes cut (0 for
    a missing, empty or whole file)."""
    path = Path(path)
    if not path.is_file() or path.stat().st_size == 0:
        return 0
    with open(path, "rb+") as f:
        f.seek(-1, os.SEEK_END)
        if f.read(1) == b"\n":
            return 0
        f.seek(0)
        data = f.read()
        cut = data.rfind(b"\n") + 1
        f.truncate(cut)
        return len(data) - cut


def open_append(path: str | Path, newline: str | None = None):
    """Open a line-based journal (JSON lines, CSV) for appending, after :func:`cut_torn_tail`: the one way the
    package's resumable jobs append, so a run killed mid-line and resumed never writes a corrupt line."""
    cut_torn_tail(path)
    return open(path, "a", encoding="utf-8", newline=newline)


def to_jsonable(x: Any) -> Any:
    """``x`` with every value JSON can hold as is: dict keys as strings, tuples as lists, numpy arrays and torch
    tensors as (nested) lists, numpy / torch scalars as Python numbers, paths as strings; any other object as its
    ``str``."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if x is None or isinstance(x, (str, bool, int, float)):
        return x
    if hasattr(x, "detach") and hasattr(x, "cpu"):  # a torch tensor
        x = x.detach().cpu().numpy()
    if hasattr(x, "tolist") and hasattr(x, "dtype"):  # numpy arrays and scalars
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    return str(x)


class FolderLock:
    """One writer per output folder: ``with FolderLock(out, "cogpose eval"):`` creates ``out/.lock`` (pid, host,
    start time) or raises :class:`~cogpose.errors.InputError` naming the process that holds it, so that two runs
    never append to one journal. A lock whose process is gone (killed run, same host) is taken over."""

    NAME = ".lock"

    def __init__(self, folder: str | Path, what: str = "cogpose"):
        self.path, self.what, self._held = Path(folder) / self.NAME, what, False

    def _holder(self) -> dict | None:
        try:
            info = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None  # gone, or not a lock this class wrote: not a live holder
        return info if isinstance(info, dict) else None

    @staticmethod
    def _alive(info: dict) -> bool:
        import socket

        if info.get("host") != socket.gethostname():
            return True  # another machine's process cannot be checked: assume it runs
        try:
            os.kill(int(info.get("pid", -1)), 0)
        except (ProcessLookupError, ValueError, OverflowError):
            return False
        except PermissionError:
            return True
        return True

    def __enter__(self) -> "FolderLock":
        import socket
        import time

        from cogpose.errors import InputError

        me = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "what": self.what,
                         "since": time.strftime("%Y-%m-%d %H:%M:%S")})  # fmt: skip
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # the lock appears with its content at once (a hard link of a written file, which fails if the lock
        # exists): no other run ever reads a lock half written and takes it for a stale one
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=".lock.")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(me)
            for _ in range(2):
                try:
                    os.link(tmp, self.path)
                except FileExistsError:
                    info = self._holder()
                    if info is not None and self._alive(info):
                        raise InputError(
                            f"out {self.path.parent}: {info.get('what', 'another run')} (pid {info.get('pid')} on "
                            f"{info.get('host')}, since {info.get('since')}) is writing there; wait for it to end "
                            "or use another --out"
                        ) from None
                    self.path.unlink(missing_ok=True)  # stale: its process is gone
                    continue
                self._held = True
                return self
        finally:
            os.unlink(tmp)
        raise InputError(f"out {self.path.parent}: could not take {self.path} (another run keeps creating it)")

    def __exit__(self, *exc: Any) -> None:
        if self._held:
            self.path.unlink(missing_ok=True)
            self._held = False
