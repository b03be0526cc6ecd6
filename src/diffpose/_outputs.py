"""Atomic result files and run folders: a run's outputs are all new or all absent.

Host-side helpers shared by `diffpose track`, `diffpose solve`, `diffpose demo` and
`diffpose batch`:

- `atomic_file(path)` / `atomic_path(path)`: write a file under a temporary name in the same
  folder and `os.replace` it onto `path` only when the writer finished; an exception (or
  SIGINT, which Python raises as `KeyboardInterrupt`) inside the writer removes the temporary
  file and leaves any previous `path` untouched.
- `check_out_dir(path)`: the output folder is usable (not a file, writable), checked before any
  work starts.
- `RunFolder`: every output of one run is written into a staging folder (a hidden sibling of
  the output folder, or a hidden folder inside it when it exists); `commit` writes `run.json`
  last, removes the previous run's outputs (those its `run.json` lists and the fixed names of
  this run kind) and moves the new ones into place. A run that fails before `commit` leaves the
  output folder exactly as it was.
- `file_digest`, `inputs_record`, `inputs_hash`: the inputs' SHA-256, recorded in `run.json`
  so that `diffpose batch` can tell a finished trial from a stale one.
"""

from __future__ import annotations

import contextlib
import datetime
import glob
import hashlib
import json
import os
import platform
import shutil
import sys
import tempfile
import threading
import time

__all__ = ["RunFolder", "atomic_file", "atomic_path", "check_out_dir", "file_digest",
           "inputs_hash", "inputs_record", "read_run_json", "versions"]

RUN_JSON = "run.json"
RUN_FORMAT = 1
_STAGING = ".diffpose-staging-"


def _umask() -> int:
    # mkstemp creates 0600 files; results should get the user's usual permissions. The umask can
    # only be read by setting it, so read it once, at import (not thread-safe later).
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _umask()

#: pyplot keeps global state: runs in threads of one process (a Dask LocalCluster with
#: processes=False) draw their figures one at a time.
PLOT_LOCK = threading.RLock()


def _temp_name(path: str, suffix: str = "") -> tuple[int, str]:
    folder = os.path.dirname(path) or "."
    base = os.path.basename(path)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{base}.", suffix=f".tmp{suffix}")
    os.chmod(tmp, 0o666 & ~_UMASK)
    return fd, tmp


@contextlib.contextmanager
def atomic_file(path, mode: str = "w", *, newline: str | None = "", encoding: str = "utf-8"):
    """`with atomic_file(path) as f:` writes to a temporary file next to `path`, renamed onto
    `path` when the block ends normally; on any exception the temporary file is removed and
    `path` (if it existed) is left as it was."""
    path = os.fspath(path)
    fd, tmp = _temp_name(path)
    try:
        if "b" in mode:
            f = os.fdopen(fd, mode)
        else:
            f = os.fdopen(fd, mode, newline=newline, encoding=encoding)
        with f:
            yield f
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_path(path):
    """`with atomic_path(path) as tmp:` for writers that take a file name (OpenCV, matplotlib):
    `tmp` keeps `path`'s extension (the writers pick the format from it) and is renamed onto
    `path` when the block ends normally, removed otherwise."""
    path = os.fspath(path)
    fd, tmp = _temp_name(path, os.path.splitext(path)[1])
    os.close(fd)
    try:
        yield tmp
        if not os.path.isfile(tmp) or os.path.getsize(tmp) == 0:
            raise OSError(f"could not write {path}")
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def check_out_dir(path, *, label: str = "out_dir") -> str:
    """Fail early, with a ValueError naming `label`, when `path` cannot become an output
    folder: it is a file, or it (or, when it does not exist yet, its nearest existing parent)
    is not a writable folder. Returns the path as a string."""
    if path is None or (isinstance(path, str) and not path.strip()):
        raise ValueError(f"{label}: no output folder given.")
    path = os.fspath(path)
    if os.path.exists(path):
        if not os.path.isdir(path):
            raise ValueError(f"{label} {path}: is a file, not a folder; give a folder for the "
                             "results.")
        if not os.access(path, os.W_OK | os.X_OK):
            raise ValueError(f"{label} {path}: the folder is not writable.")
        return path
    parent = os.path.dirname(os.path.abspath(path))
    while not os.path.exists(parent):
        up = os.path.dirname(parent)
        if up == parent:
            break
        parent = up
    if not os.path.isdir(parent):
        raise ValueError(f"{label} {path}: {parent} is a file, so the folder cannot be "
                         "created.")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{label} {path}: cannot create the folder ({parent} is not "
                         "writable).")
    return path


def file_digest(path, *, chunk: int = 1 << 20) -> str:
    """SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _files_of(path) -> list[str]:
    path = os.fspath(path)
    if os.path.isdir(path):
        return sorted(os.path.join(dp, f) for dp, _, fs in os.walk(path) for f in fs
                      if not f.startswith("."))
    if os.path.exists(path):
        return [path]
    return sorted(p for p in glob.glob(path) if os.path.isfile(p))


def inputs_record(inputs: dict) -> dict:
    """`{role: value}` → `{role: {"path", "sha256", "bytes"}}` for file arguments (a folder or
    glob: one digest over its files, with `"files"` their count); lists give lists; other
    values (numbers, marker names, in-memory arrays described by a string) are kept as they
    are."""
    out = {}
    for role, value in inputs.items():
        if isinstance(value, (list, tuple)):
            out[role] = [inputs_record({"x": v})["x"] for v in value]
        elif isinstance(value, (str, os.PathLike)) and _files_of(value):
            files = _files_of(value)
            if len(files) == 1 and os.fspath(value) == files[0]:
                out[role] = {"path": os.path.abspath(files[0]), "sha256": file_digest(files[0]),
                             "bytes": os.path.getsize(files[0])}
            else:
                h = hashlib.sha256()
                for f in files:
                    h.update(os.path.basename(f).encode() + b"\0" + file_digest(f).encode())
                out[role] = {"path": os.path.abspath(os.fspath(value)), "sha256": h.hexdigest(),
                             "files": len(files),
                             "bytes": sum(os.path.getsize(f) for f in files)}
        else:
            out[role] = value
    return out


def inputs_hash(record: dict, options: dict) -> str:
    """One SHA-256 over the inputs' contents (not their paths) and the options."""
    def strip(v):
        if isinstance(v, dict):
            return {k: strip(x) for k, x in v.items() if k != "path"}
        if isinstance(v, list):
            return [strip(x) for x in v]
        return v

    text = json.dumps({"inputs": strip(record), "options": options}, sort_keys=True,
                      default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def versions() -> dict:
    """Versions of diffpose, Python and the numerical libraries, for `run.json`."""
    from importlib import metadata

    out = {"python": platform.python_version(), "platform": platform.platform()}
    from . import __version__

    out["diffpose"] = __version__
    for dist in ("jax", "jaxlib", "equinox", "optimistix", "numpy", "opencv-python-headless"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            out[dist] = metadata.version(dist)
    return out


def read_run_json(out_dir) -> dict | None:
    """The `run.json` of an output folder, or None when there is none (or it is unreadable:
    an unfinished run)."""
    p = os.path.join(os.fspath(out_dir), RUN_JSON)
    try:
        with open(p, encoding="utf-8") as f:
            data = json.load(f)
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _safe_relative(name) -> str | None:
    if not isinstance(name, str) or not name or os.path.isabs(name):
        return None
    norm = os.path.normpath(name)
    if norm.startswith("..") or norm in (".", RUN_JSON):
        return None
    return norm


def _remove(path: str) -> None:
    if os.path.isdir(path) and not os.path.islink(path):
        shutil.rmtree(path)
    elif os.path.lexists(path):
        os.unlink(path)


class RunFolder:
    """The outputs of one run, staged and then moved into `out_dir` all together.

    ```python
    with RunFolder(out_dir, kind="track", owned=("poses.csv", "overlays")) as run:
        write_something(run.path("poses.csv"))
        run.commit(inputs=..., options=..., bodies=...)
    ```
    `path(name)` is where to write output `name` (a path relative to the output folder;
    parent folders are created). `commit(**info)` writes `run.json` (kind, inputs, versions,
    options, per-body statuses, the outputs, timing, plus `info`) into the staging folder,
    then deletes the previous `run.json`, the outputs it listed and the `owned` names of this
    run kind, and moves the staged outputs in, `run.json` last. Leaving the `with` block
    without `commit` (an exception) removes the staging folder and changes nothing in
    `out_dir`.
    """

    def __init__(self, out_dir, *, kind: str, owned=(), label: str = "out_dir"):
        self.out_dir = check_out_dir(out_dir, label=label)
        self.kind = kind
        self.owned = tuple(owned)
        self.staging: str | None = None
        self.committed = False
        self._t0 = time.perf_counter()
        self._created = None

    def __enter__(self) -> "RunFolder":
        if os.path.isdir(self.out_dir):
            self.staging = tempfile.mkdtemp(prefix=_STAGING + self.kind + "-", dir=self.out_dir)
        else:
            parent = os.path.dirname(os.path.abspath(self.out_dir))
            os.makedirs(parent, exist_ok=True)
            base = os.path.basename(os.path.abspath(self.out_dir))
            self.staging = tempfile.mkdtemp(prefix=f".{base}{_STAGING}{self.kind}-", dir=parent)
        os.chmod(self.staging, 0o777 & ~_UMASK)
        self._created = datetime.datetime.now(datetime.timezone.utc).isoformat(
            timespec="seconds")
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if self.staging is not None and os.path.exists(self.staging):
            shutil.rmtree(self.staging, ignore_errors=True)
        return False

    def path(self, name: str) -> str:
        """Where to write output `name` (relative to the output folder) while staging."""
        if self.staging is None:
            raise RuntimeError("RunFolder.path outside its `with` block.")
        rel = _safe_relative(name)
        if rel is None:
            raise ValueError(f"output name {name!r} must be a relative path inside the folder.")
        p = os.path.join(self.staging, rel)
        os.makedirs(os.path.dirname(p), exist_ok=True)
        return p

    def final(self, name: str) -> str:
        """Where output `name` will be after `commit`."""
        return os.path.join(self.out_dir, os.path.normpath(name))

    @staticmethod
    def _staged(stage: str) -> list[str]:
        names = []
        for dp, _dirs, files in os.walk(stage):
            for f in files:
                names.append(os.path.relpath(os.path.join(dp, f), stage))
        return sorted(names)

    def commit(self, **info) -> dict:
        """Write `run.json` and move every staged output into the output folder; returns the
        `run.json` content."""
        stage = self.staging
        if stage is None:
            raise RuntimeError("RunFolder.commit outside its `with` block (or a second commit).")
        staged = [n for n in self._staged(stage) if n != RUN_JSON]
        top = sorted({n.split(os.sep)[0] for n in staged})
        record = {"format": RUN_FORMAT, "kind": self.kind, "complete": True,
                  "started_utc": self._created,
                  "seconds": round(time.perf_counter() - self._t0, 3),
                  "versions": versions(), "argv": list(sys.argv)}
        record.update(info)
        record["outputs"] = staged
        with atomic_file(os.path.join(stage, RUN_JSON)) as f:
            json.dump(record, f, indent=2, sort_keys=False, default=_json_default)
            f.write("\n")
        if not os.path.isdir(self.out_dir):
            os.replace(stage, self.out_dir)
        else:
            old = read_run_json(self.out_dir)
            # no run.json while the folder is in between two runs: it marks a complete run
            with contextlib.suppress(FileNotFoundError):
                os.unlink(os.path.join(self.out_dir, RUN_JSON))
            stale = set(self.owned) | set(top)
            if old is not None:
                stale |= {r for r in map(_safe_relative, old.get("outputs", [])) if r}
            staging = os.path.abspath(stage)
            for name in sorted(stale):
                target = os.path.abspath(os.path.join(self.out_dir, name))
                if os.path.commonpath([target, staging]) == staging:
                    continue
                _remove(target)
            for name in top:
                os.replace(os.path.join(stage, name), os.path.join(self.out_dir, name))
            os.replace(os.path.join(stage, RUN_JSON),
                       os.path.join(self.out_dir, RUN_JSON))
            os.rmdir(stage)
        self.staging = None
        self.committed = True
        return record


def _json_default(obj):
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return str(obj)
