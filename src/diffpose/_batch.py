"""`diffpose batch study.toml`: many trials as Dask tasks, finished ones skipped.

A study file (TOML, read with `tomllib`) lists trials; each is a `diffpose solve` (2D points) or a
`diffpose track` (images) job. Layout (relative paths are relative to the study file):

```toml
[study]
out = "results"                 # each trial writes into results/<trial name>/

[defaults]                      # any trial key; a trial's own value wins
calibration = "cam1_MayaCam.txt"
units = "cm"
fps = 250
moving = "jaw"
reference = "skull"

[defaults.bodies]               # points trials: name = reference file | "FILE:m1,m2" | [names]
jaw = "jaw_ref.csv"
skull = "skull_ref.csv"

[[trial]]
name = "trial01"
points = "trial01_2dpts.csv"

[[trial]]
name = "knee03"
frames = "knee03.dcm"           # an images trial (diffpose track)
bodies = ["femur.csv", "tibia.csv"]
initial = "knee03_initial.csv"
polarity = "dark"
```

Each trial is one task (`client.submit(run_trial, spec)`) on a `dask.distributed` cluster: a
`LocalCluster` of worker processes by default, or an existing scheduler (`scheduler=ADDRESS`,
for more than one machine; the input and output folders must then be visible to every worker
under the same paths). A trial is *finished* when `out/<trial>/run.json` exists and records the
SHA-256 of the trial's current inputs and options (`inputs_hash`); finished trials are skipped
without starting a cluster task. A trial that raises, or whose worker process dies (the
scheduler's `KilledWorker` after `allowed_failures` retries), is reported failed with its
message; the others complete. `batch_summary.csv` in the study's output folder has one row per
trial and body (state, status counts, error), written atomically after every trial has ended.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import logging
import os
import re
import time
from collections.abc import Callable, Sequence

from ._outputs import atomic_file, inputs_hash, inputs_record, read_run_json

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    # tomli is a dependency on Python < 3.11 only, so it may be absent where this is checked.
    import tomli as tomllib  # pyright: ignore[reportMissingImports]

__all__ = ["BatchReport", "TrialResult", "load_study", "run_batch", "run_trial"]

_POINTS_KEYS = {"points", "calibration", "bodies", "markers3d", "camera", "units", "fps",
                "smooth", "smoothing", "sigma_px", "moving", "reference", "sequence",
                "one_based", "y_up", "likelihood_threshold", "points_distorted", "image_size",
                "pixel_spacing_mm", "radius_mm", "plots"}
_IMAGES_KEYS = {"frames", "calibration", "bodies", "initial", "polarity", "fps", "sigma_px",
                "moving", "reference", "sequence", "overlays"}
_FILE_KEYS = {"points", "calibration", "markers3d", "frames", "initial"}
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
SUMMARY = "batch_summary.csv"


@dataclasses.dataclass(frozen=True)
class TrialResult:
    """One trial's outcome: `state` is "done", "skipped" (finished before, inputs unchanged) or
    "failed" (`error` says why); `bodies` maps body name to its status counts."""

    name: str
    kind: str
    state: str
    out_dir: str
    error: str = ""
    seconds: float = 0.0
    bodies: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class BatchReport:
    """All trials' results and the summary file."""

    trials: list
    summary_path: str

    @property
    def ok(self) -> bool:
        """No trial failed."""
        return all(t.state != "failed" for t in self.trials)

    def counts(self) -> dict:
        out = {"done": 0, "skipped": 0, "failed": 0}
        for t in self.trials:
            out[t.state] += 1
        return out

    def __getitem__(self, name: str) -> TrialResult:
        for t in self.trials:
            if t.name == name:
                return t
        raise KeyError(name)

    def report(self) -> str:
        c = self.counts()
        lines = [f"{len(self.trials)} trial(s): {c['done']} done, {c['skipped']} skipped "
                 f"(finished before), {c['failed']} failed"]
        for t in self.trials:
            line = f"  {t.name:<24} {t.state:<8}"
            if t.state == "failed":
                line += f" {t.error}"
            elif t.bodies:
                line += " " + "; ".join(
                    f"{b}: {c.get('OK', 0)} OK" for b, c in t.bodies.items())
            lines.append(line)
        lines.append(f"summary: {self.summary_path}")
        return "\n".join(lines)


# --- the study file ------------------------------------------------------------------------------
def _resolve(base, value):
    return value if os.path.isabs(value) else os.path.normpath(os.path.join(base, value))


def _body_specs(path, trial, kind, bodies, base):
    where = f"{path}: trial {trial!r}: bodies"
    if kind == "images":
        if isinstance(bodies, str):
            bodies = [bodies]
        if not isinstance(bodies, list) or not bodies or not all(
                isinstance(b, str) for b in bodies):
            raise ValueError(f"{where} must be a list of body CSV files for an images trial.")
        return [_resolve(base, b) for b in bodies]
    if not isinstance(bodies, dict) or not bodies:
        raise ValueError(f"{where} must be a table name = reference file, \"FILE:m1,m2,...\" or "
                         "a list of marker names.")
    out = {}
    for name, spec in bodies.items():
        if isinstance(spec, str):
            file, colon, names = spec.rpartition(":")
            if colon and "," in names and not os.path.isfile(_resolve(base, spec)):
                out[name] = [_resolve(base, file), [m.strip() for m in names.split(",")]]
            else:
                out[name] = _resolve(base, spec)
        elif isinstance(spec, list) and all(isinstance(m, str) for m in spec):
            out[name] = list(spec)
        elif isinstance(spec, dict) and set(spec) <= {"file", "markers"} and "file" in spec:
            out[name] = (_resolve(base, spec["file"]) if "markers" not in spec
                         else [_resolve(base, spec["file"]), list(spec["markers"])])
        else:
            raise ValueError(f"{where}.{name}: expected a file, \"FILE:m1,m2,...\", a list of "
                             f"marker names or {{file = ..., markers = [...]}}; got {spec!r}.")
    return out


def load_study(path) -> dict:
    """Parse and check a study file: `{"path", "out", "trials": [spec, ...]}` where each spec
    is a dict with `name`, `kind` ("points" or "images"), `out_dir` and the trial's keys with
    paths made absolute. Every problem is a ValueError naming the file, the trial and the key."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except OSError as err:
        raise ValueError(f"{path}: cannot read the study file ({err.strerror}).") from None
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not a valid TOML file ({err}).") from None
    unknown = set(data) - {"study", "defaults", "trial"}
    if unknown:
        raise ValueError(f"{path}: unknown table(s) {', '.join(sorted(unknown))} (expected "
                         "[study], [defaults] and [[trial]]).")
    base = os.path.dirname(os.path.abspath(path))
    study = data.get("study", {})
    if not isinstance(study, dict) or set(study) - {"out"}:
        raise ValueError(f"{path}: [study] takes only out = \"folder\".")
    stem = os.path.splitext(os.path.basename(path))[0]
    out = _resolve(base, study.get("out", f"{stem}_results"))
    defaults = data.get("defaults", {})
    trials = data.get("trial", [])
    if not isinstance(trials, list) or not trials:
        raise ValueError(f"{path}: no [[trial]] entries.")
    specs, seen = [], set()
    for k, trial in enumerate(trials, start=1):
        if not isinstance(trial, dict):
            raise ValueError(f"{path}: trial {k} is not a table.")
        name = trial.get("name")
        if not isinstance(name, str) or not _NAME.match(name):
            raise ValueError(f"{path}: trial {k}: name = {name!r} must be a file-name-safe "
                             "string (letters, digits, _ . -).")
        if name in seen:
            raise ValueError(f"{path}: two trials are named {name!r}.")
        seen.add(name)
        if "points" in trial and "frames" in trial:
            raise ValueError(f"{path}: trial {name!r}: give points or frames, not both.")
        kind = "points" if "points" in trial else "images" if "frames" in trial else None
        if kind is None:
            raise ValueError(f"{path}: trial {name!r}: give points = \"2D points file\" or "
                             "frames = \"radiographs\".")
        allowed = _POINTS_KEYS if kind == "points" else _IMAGES_KEYS
        merged = {key: v for key, v in defaults.items() if key in allowed}
        bad_default = set(defaults) - _POINTS_KEYS - _IMAGES_KEYS
        if bad_default:
            raise ValueError(f"{path}: [defaults]: unknown key(s) "
                             f"{', '.join(sorted(bad_default))}.")
        for key, v in trial.items():
            if key == "name":
                continue
            if key not in allowed:
                raise ValueError(f"{path}: trial {name!r}: unknown key {key!r} for a {kind} "
                                 f"trial (keys: {', '.join(sorted(allowed))}).")
            merged[key] = v
        if "calibration" not in merged or "bodies" not in merged:
            raise ValueError(f"{path}: trial {name!r}: needs calibration and bodies (in the "
                             "trial or in [defaults]).")
        for key in _FILE_KEYS & set(merged):
            if not isinstance(merged[key], str):
                raise ValueError(f"{path}: trial {name!r}: {key} must be a path string.")
            merged[key] = _resolve(base, merged[key])
        merged["bodies"] = _body_specs(path, name, kind, merged["bodies"], base)
        specs.append({"name": name, "kind": kind, "out_dir": os.path.join(out, name),
                      **merged})
    return {"path": path, "out": out, "trials": specs}


def _trial_files(spec) -> dict:
    files = {k: spec[k] for k in sorted(_FILE_KEYS & set(spec))}
    bodies = spec["bodies"]
    if isinstance(bodies, list):
        files["bodies"] = list(bodies)
    else:
        files["bodies"] = [v if isinstance(v, str) else v[0] for v in bodies.values()
                           if isinstance(v, str) or (len(v) == 2 and isinstance(v[1], list))]
    return files


def trial_hash(spec) -> str:
    """SHA-256 over the trial's input files' contents and its options (paths excluded, so a
    moved study with the same data is still finished)."""
    record = inputs_record(_trial_files(spec))
    options = {k: v for k, v in spec.items() if k not in _FILE_KEYS | {"out_dir", "name"}}
    if isinstance(options.get("bodies"), dict):  # marker lists matter, file paths do not
        options["bodies"] = {n: (v[1] if isinstance(v, list) and len(v) == 2
                                 and isinstance(v[1], list) else v if isinstance(v, list)
                                 else "file") for n, v in options["bodies"].items()}
    elif isinstance(options.get("bodies"), list):
        options["bodies"] = [os.path.basename(b) for b in options["bodies"]]
    from . import __version__

    options["diffpose"] = __version__
    return inputs_hash(record, options)


# --- one trial (runs on a worker) ----------------------------------------------------------------

def run_trial(spec: dict) -> dict:
    """Run one trial spec (from `load_study`, plus `"batch"`: `{"inputs_hash", "study"}`) and
    return a small summary `{"name", "seconds", "bodies": {name: status counts}}`. Runs on a
    Dask worker; raises on failure (the batch reports the message)."""
    if os.environ.get("DIFFPOSE_NO_CACHE", "") in ("", "0"):
        from ._cache import enable_compilation_cache

        try:
            enable_compilation_cache()
        except OSError:
            pass
    t0 = time.perf_counter()
    info = {"batch": spec.get("batch", {})}
    if spec["kind"] == "points":
        from .pipeline import solve_points

        bodies = {n: (tuple(v) if isinstance(v, list) and len(v) == 2
                      and isinstance(v[1], list) else v) for n, v in spec["bodies"].items()}
        keys = _POINTS_KEYS - {"points", "calibration", "bodies"}
        kwargs = {k: spec[k] for k in keys if k in spec}
        if "image_size" in kwargs:
            kwargs["image_size"] = tuple(kwargs["image_size"])
        sol = solve_points(spec["points"], bodies, spec["calibration"],
                           out_dir=spec["out_dir"], run_info=info, **kwargs)
        counts = sol.status_counts()
    else:
        from .pipeline import run_track

        keys = _IMAGES_KEYS - {"frames", "calibration", "bodies", "initial"}
        kwargs = {k: spec[k] for k in keys if k in spec}
        s = run_track(spec["frames"], spec["bodies"], spec["calibration"], spec.get("initial"),
                      spec["out_dir"], progress=False, run_info=info, **kwargs)
        counts = {n: b["status_counts"].get("fit", b["status_counts"]["track"])
                  for n, b in s["run"]["bodies"].items()}
    return {"name": spec["name"], "seconds": time.perf_counter() - t0, "bodies": counts}


# --- the batch -----------------------------------------------------------------------------------
def _finished(spec, digest) -> bool:
    run = read_run_json(spec["out_dir"])
    return bool(run and run.get("complete") and
                run.get("batch", {}).get("inputs_hash") == digest)


def _counts_from_run(spec) -> dict:
    run = read_run_json(spec["out_dir"]) or {}
    out = {}
    for n, b in run.get("bodies", {}).items():
        c = b.get("status_counts", {})
        out[n] = c.get("fit", c.get("track", c)) if "track" in c or "fit" in c else c
    return out


def _message(exc: BaseException) -> str:
    from distributed import KilledWorker

    if isinstance(exc, KilledWorker):
        return ("the worker running this trial died (KilledWorker: the process exited or was "
                "killed, e.g. out of memory)")
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".strip()


def _write_summary(path, results) -> str:
    from .estimate import Status

    codes = [s.name for s in Status]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["trial", "kind", "state", "body", "frames", *(c.lower() for c in codes),
                "seconds", "error", "out_dir"])
    for r in results:
        bodies = r.bodies or {"": {}}
        for b, c in bodies.items():
            frames = sum(c.values()) if c else ""
            w.writerow([r.name, r.kind, r.state, b, frames,
                        *((c.get(code, 0) if c else "") for code in codes),
                        f"{r.seconds:.2f}", r.error, r.out_dir])
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with atomic_file(path) as f:
        f.write(buf.getvalue())
    return path


def _default_workers() -> int:
    return max(1, min(4, os.cpu_count() or 1))


def run_batch(study, *, scheduler: str | None = None, workers: int | None = None,
              threads_per_worker: int = 1, processes: bool = True, force: bool = False,
              only: Sequence[str] | None = None, allowed_failures: int = 1,
              runner: Callable[[dict], dict] | None = None, verbose: bool = False
              ) -> BatchReport:
    """Run a study's trials on Dask; return a `BatchReport` (and write `batch_summary.csv`).

    Arguments:
        study: the study TOML file (see the module docstring), or `load_study`'s result.
        scheduler: address of a running `dask.distributed` scheduler; default a
            `LocalCluster` with `workers` workers (default: the CPU count, at most 4) of
            `threads_per_worker` threads, worker processes unless `processes=False` (threads
            of this process; a trial that kills its process then kills the batch).
        force: rerun finished trials too.
        only: run only these trials (others are not reported).
        allowed_failures: how many worker deaths a trial may cause before it is failed
            (`distributed.scheduler.allowed-failures`; a LocalCluster only). A task that was
            merely queued on a dying worker is rescheduled, so 1 (default) keeps one crash
            from failing a bystander trial while a trial that always crashes fails after 2.
        runner: the function run for each trial spec (default `run_trial`); it must be
            importable by the workers.

    A trial's failure (an exception, or its worker dying) is reported in its `TrialResult` and
    the summary; the other trials complete. Only the study file's own errors raise (a
    ValueError naming the file, trial and key).
    """
    spec = study if isinstance(study, dict) else load_study(study)
    trials = spec["trials"]
    if only is not None:
        missing = sorted(set(only) - {t["name"] for t in trials})
        if missing:
            raise ValueError(f"{spec['path']}: no trial(s) named {', '.join(missing)}.")
        trials = [t for t in trials if t["name"] in set(only)]
    if isinstance(threads_per_worker, bool) or threads_per_worker < 1:
        raise ValueError(f"threads_per_worker must be at least 1; got {threads_per_worker!r}.")
    if workers is not None and (isinstance(workers, bool) or workers < 1):
        raise ValueError(f"workers must be at least 1; got {workers!r}.")
    runner = run_trial if runner is None else runner
    results: dict[str, TrialResult] = {}
    todo = []
    for t in trials:
        try:
            digest = trial_hash(t)
        except (OSError, ValueError) as err:  # a missing or unreadable input file
            results[t["name"]] = TrialResult(t["name"], t["kind"], "failed", t["out_dir"],
                                             error=f"inputs: {err}")
            continue
        if not force and _finished(t, digest):
            results[t["name"]] = TrialResult(t["name"], t["kind"], "skipped", t["out_dir"],
                                             bodies=_counts_from_run(t))
            continue
        todo.append(dict(t, batch={"inputs_hash": digest, "study": spec["path"]}))
    if todo:
        _run_on_dask(todo, results, runner, scheduler=scheduler,
                     workers=workers or min(_default_workers(), len(todo)),
                     threads_per_worker=threads_per_worker, processes=processes,
                     allowed_failures=allowed_failures, verbose=verbose)
    ordered = [results[t["name"]] for t in trials]
    path = _write_summary(os.path.join(spec["out"], SUMMARY), ordered)
    report = BatchReport(ordered, path)
    if verbose:
        print(report.report())
    return report


def _run_on_dask(todo, results, runner, *, scheduler, workers, threads_per_worker, processes,
                 allowed_failures, verbose) -> None:
    import dask.config
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    with dask.config.set({"distributed.scheduler.allowed-failures": int(allowed_failures)}):
        if scheduler is None:
            # None turns the dashboard off (LocalCluster tests `is not None`); distributed's
            # unannotated parameter is inferred as str from its default ":8787".
            cluster = LocalCluster(n_workers=workers, threads_per_worker=threads_per_worker,
                                   processes=processes,
                                   dashboard_address=None,  # pyright: ignore[reportArgumentType]
                                   silence_logs=logging.CRITICAL)
            client = Client(cluster)
        else:
            client = Client(scheduler)
        try:
            futures = {}
            for t in todo:
                fut = client.submit(runner, t, key=f"diffpose-trial-{t['name']}-"
                                    f"{t['batch']['inputs_hash'][:12]}", pure=False, retries=0)
                futures[fut] = t
            for fut in as_completed(list(futures)):
                t = futures[fut]
                try:
                    out = fut.result()
                    results[t["name"]] = TrialResult(
                        t["name"], t["kind"], "done", t["out_dir"],
                        seconds=float(out.get("seconds", 0.0)), bodies=out.get("bodies", {}))
                except Exception as exc:  # noqa: BLE001  (a trial's failure is a result)
                    results[t["name"]] = TrialResult(t["name"], t["kind"], "failed",
                                                     t["out_dir"], error=_message(exc))
                if verbose:
                    r = results[t["name"]]
                    print(f"{r.name}: {r.state}" + (f" ({r.error})" if r.error else ""),
                          flush=True)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
