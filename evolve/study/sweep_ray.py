"""The Ray backend of a sweep: each replication is one Ray task running ``evolve.study.sweep.execute_run``.

By default a LOCAL Ray instance is started for the sweep and stopped after it, loopback only:
``ray.init(address="local", num_cpus=..., include_dashboard=False, object_store_memory=100 MB,
_node_ip_address="127.0.0.1")`` with ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` in the environment
(without it Ray binds every interface and the machine's outside address even when told
127.0.0.1; Ray reads it at import, so it is set before Ray is imported, see ``_loopback_only``;
it is set for the local instance only and restored afterwards) and ``RAY_USAGE_STATS_ENABLED=0``
(no usage report). With ``address`` the sweep joins an existing cluster instead
(``ray.init(address=ADDR)``); the project must be installed on its nodes.

Each task asks for one CPU and runs numba with one thread, so a 2-CPU instance runs two
replications at a time. Results are identical to the local backend for the same seeds (a run is
a pure function of its config and seed). Each task returns its run's small files
(config.toml, history.csv, best.npz, run.json, summary.json); the driver writes those it does
not already have byte for byte, so on a cluster without a shared file system the finished runs
still land under ``--out`` (checkpoints of unfinished runs stay on the node that ran them).
Progress is read from the run directories, as for the local backend: on a cluster without a
shared file system the bar moves only as runs come back.

Ray is an optional extra: ``pip install -e ".[ray]"``; ``ray_available()`` says whether it is
importable here.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import time
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

from evolve import run_dir as rd
from evolve.study.summary import SUMMARY_FILE
from evolve.study.sweep import Progress, RunSpec, SweepError, SweepResult, execute_run, run_state
from maps.files import atomic_write_bytes

if TYPE_CHECKING:
    from evolve.trainer import RecorderFactory

LOCAL_NUM_CPUS = 2
OBJECT_STORE_BYTES = 100 * 1024 * 1024
RETURNED_FILES = (rd.CONFIG_FILE, rd.HISTORY_FILE, rd.BEST_FILE, rd.RUN_FILE, SUMMARY_FILE)


def ray_available() -> bool:
    """Whether Ray is installed (without importing it: see ``ray_session``)."""
    import importlib.util

    return importlib.util.find_spec("ray") is not None


@contextlib.contextmanager
def _env(values: dict[str, str]) -> Iterator[None]:
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextlib.contextmanager
def _loopback_only() -> Iterator[None]:
    """Ray reads RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER once, when it is first imported
    (``ray._private.ray_constants.ENABLE_RAY_CLUSTER``); set after that import, the variable has
    no effect and the local instance listens on every interface ("::") and its runtime-env agent
    on the machine's outside address, although told 127.0.0.1 (the test checks the sockets). So
    the variable is set before the import, and the constant is forced for a Ray that this
    process imported earlier; both are restored when the local instance is shut down."""
    with _env({"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}):
        import ray._private.ray_constants as ray_constants

        old = ray_constants.ENABLE_RAY_CLUSTER
        ray_constants.ENABLE_RAY_CLUSTER = False
        try:
            yield
        finally:
            ray_constants.ENABLE_RAY_CLUSTER = old


@contextlib.contextmanager
def ray_session(address: str | None = None, *, num_cpus: int = LOCAL_NUM_CPUS) -> Iterator[Any]:
    """A Ray connection for the sweep: a loopback-only local instance (default) or ``address``.
    A session already open in this process (``ray.is_initialized()``) is used as it is."""
    if not ray_available():
        raise SweepError('--backend ray needs Ray: pip install -e ".[ray]" (or use --backend local)')
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if address is not None:
        import ray

        if ray.is_initialized():
            yield ray
            return
        ray.init(address=address, logging_level="WARNING")
        try:
            yield ray
        finally:
            ray.shutdown()
        return
    with _loopback_only():
        import ray

        if ray.is_initialized():
            yield ray
            return
        ray.init(
            address="local",
            num_cpus=num_cpus,
            include_dashboard=False,
            object_store_memory=OBJECT_STORE_BYTES,
            _node_ip_address="127.0.0.1",
            logging_level="WARNING",
            log_to_driver=True,
            configure_logging=True,
        )
        try:
            yield ray
        finally:
            ray.shutdown()


def _task(
    spec: RunSpec, recorder_factory: RecorderFactory | None, fresh_episodes: int | None
) -> dict[str, Any]:
    res = execute_run(
        spec, threads=1, recorder_factory=recorder_factory, handle_sigint=False, fresh_episodes=fresh_episodes
    )
    files = {}
    for name in RETURNED_FILES:
        p = spec.run_dir / name
        if p.is_file():
            files[name] = p.read_bytes()
    res["files"] = files
    return res


def _land(spec: RunSpec, files: dict[str, bytes]) -> None:
    """Write the returned files the driver lacks (a cluster without a shared file system)."""
    spec.run_dir.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        p = spec.run_dir / name
        try:
            if p.read_bytes() == data:
                continue
        except OSError:
            pass
        atomic_write_bytes(p, data)


def run_ray(
    specs: Sequence[RunSpec],
    *,
    address: str | None = None,
    num_cpus: int = LOCAL_NUM_CPUS,
    recorder_factory: RecorderFactory | None = None,
    fresh_episodes: int | None = None,
    progress: Progress | None = None,
    poll_s: float = 0.5,
) -> SweepResult:
    """Run ``specs`` as Ray tasks (finished runs are skipped here, without a task); each task
    records evolution.rrd with ``recorder_factory`` (None: no recording)."""
    t0 = time.perf_counter()
    # Absolute run directories: a task's working directory is not the driver's.
    specs = [dataclasses.replace(s, run_dir=s.run_dir.resolve()) for s in specs]
    results: list[dict[str, Any]] = []
    todo = []
    for spec in specs:
        if run_state(spec) == "finished":
            results.append(
                execute_run(spec, recorder_factory=recorder_factory, fresh_episodes=fresh_episodes)
            )
        else:
            todo.append(spec)
    if not todo:
        return SweepResult(results, False, time.perf_counter() - t0)
    interrupted = False
    with ray_session(address, num_cpus=num_cpus) as ray:
        task = ray.remote(num_cpus=1, max_retries=0)(_task)
        refs = {task.remote(spec, recorder_factory, fresh_episodes): spec for spec in todo}
        try:
            while refs:
                ready, _ = ray.wait(list(refs), num_returns=1, timeout=poll_s)
                for ref in ready:
                    spec = refs.pop(ref)
                    try:
                        res = ray.get(ref)
                        _land(spec, res.pop("files", {}))
                    except Exception as exc:  # noqa: BLE001 - a failed task is reported, the rest go on
                        res = {
                            "label": spec.label,
                            "status": "failed",
                            "error": str(exc).strip().splitlines()[-1]
                            if str(exc).strip()
                            else type(exc).__name__,
                        }
                    results.append(res)
                    if progress is not None:
                        progress.run_finished()
                if progress is not None:
                    progress.poll()
        except KeyboardInterrupt:
            interrupted = True
            for ref in refs:
                ray.cancel(ref, force=True)
    return SweepResult(results, interrupted, time.perf_counter() - t0)
