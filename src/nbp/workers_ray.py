"""The Ray executor of :func:`nbp.workers.ordered_map`: one actor per worker, set up once (its
initializer: a simulator config, a loaded checkpoint), items dispatched to the actors that are up,
results yielded in item order, so that the driver commits the same files as with the local pool.

Files the items refer to (a benchmark's scenes, a checkpoint) travel once through Ray's object store
(:func:`ship`): a worker uses the driver's path where it holds the same bytes (one machine, a shared
folder), else a copy unpacked once per machine under the temporary folder (:func:`worker_path`).

Imported only by ``--executor ray``: ``ray`` is needed by nothing else.
"""

from __future__ import annotations

import hashlib
import logging
import os
import sys
from pathlib import Path

from nbp.errors import NbpError

#: Times a worker that died (a lost machine, the out-of-memory killer) is started again, and its
#: item run again, before the run stops with an error: items are deterministic, and the driver
#: writes what they return, so a retried item gives the same result and is committed once.
RETRIES = 3
#: Items queued at a worker at once: the next one is there when it finishes (no round trip idle).
DEPTH = 2


def import_ray():
    try:
        import ray
    except ImportError:
        raise NbpError("--executor ray needs the ray package, which is not installed here (`make setup` installs "
                       "the pinned one; or pip install -e \".[ray]\")") from None
    return ray


def connect(address: str | None):
    """This process's connection to Ray: an instance it already has (``ray.init`` called before,
    as a test does), the cluster at ``address`` (``auto``: the one started on this machine with
    ``ray start``; else ``HOST:PORT``), or a local instance started here (``address`` None and no
    ``RAY_ADDRESS``), which stops with this process. Unreachable: one-line ``NbpError``."""
    ray = import_ray()
    if ray.is_initialized():
        return ray
    kwargs = {"include_dashboard": False, "logging_level": logging.ERROR, "log_to_driver": True}
    if address is None and os.environ.get("RAY_ADDRESS"):
        address = os.environ["RAY_ADDRESS"]
    if address and address != "auto" and "://" not in address:
        _check_reachable(address)  # Ray itself retries an unreachable address for minutes
    try:
        if address:
            ray.init(address=address, **kwargs)
        else:
            start_local(**kwargs)
    except Exception as exc:  # ConnectionError, a bad address (ValueError), a version mismatch (RuntimeError)
        lines = [line for line in str(exc).splitlines() if line.strip()]
        first = lines[0] if lines else type(exc).__name__
        where = f"the Ray cluster at {address}" if address else "a local Ray instance"
        raise NbpError(f"cannot connect to {where}: {first}" + (
            " (start one with `ray start --head`, see docs/cluster.md)" if address else "")) from None
    return ray


#: Tries of :func:`start_local`: on a machine busy with other work Ray's agents (Python processes)
#: can take longer to start than its raylet waits for them (about 15 s, not configurable), and
#: the start fails; a second try finds their modules in the page cache.
LOCAL_START_TRIES = 3


def start_local(num_cpus: int | None = None, **kwargs):
    """Start a Ray instance on this machine for this process (stopped with it)."""
    import ray

    os.environ.setdefault("RAY_agent_register_timeout_ms", "120000")  # the agents' registration, after their start
    kwargs = {"include_dashboard": False, "logging_level": logging.ERROR, **kwargs}
    for attempt in range(LOCAL_START_TRIES):
        try:
            return ray.init(num_cpus=num_cpus, **kwargs)
        except Exception as exc:
            if "timed out during startup" not in str(exc) or attempt == LOCAL_START_TRIES - 1:
                raise
            ray.shutdown()
            print(f"Ray's local start timed out (a busy machine?); trying again ({attempt + 2} of "
                  f"{LOCAL_START_TRIES})", file=sys.stderr, flush=True)


def _check_reachable(address: str, timeout: float = 10.0) -> None:
    import socket

    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or not host:
        raise NbpError(f"--ray-address {address!r} is not HOST:PORT or auto")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as exc:
        raise NbpError(f"cannot reach the Ray cluster at {address}: {exc.strerror or exc} (is `ray start --head` "
                       "running there? see docs/cluster.md)") from None


def cluster_cpus() -> int:
    """CPUs of the cluster this process is connected to (at least 1)."""
    import ray

    return max(1, int(ray.cluster_resources().get("CPU", 1)))


# -- files sent through the object store ----------------------------------------------------------
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def ship(files: dict[str, list[str]]) -> dict:
    """Put each group of ``files`` (key: a path the items name, a scene folder or a file; value:
    the files it needs, at or under the key's folder) into the object store once; returns what a
    worker needs to find or unpack them: key -> ``{"abs", "name", "digest", "files", "ref"}``
    (``files``: relative path -> SHA-256; relative to the key's parent folder)."""
    import ray

    shipped = {}
    for key, paths in files.items():
        base = Path(key).resolve()
        anchor = base.parent
        entries, blobs, digest = {}, {}, hashlib.sha256()
        for p in sorted({str(Path(p).resolve()) for p in paths}):
            rel = os.path.relpath(p, anchor)
            data = Path(p).read_bytes()
            entries[rel] = hashlib.sha256(data).hexdigest()
            blobs[rel] = data
            digest.update(rel.encode() + b"\0" + entries[rel].encode() + b"\0")
        shipped[key] = {"abs": str(base), "name": base.name, "digest": digest.hexdigest()[:24], "files": entries,
                        "ref": ray.put(blobs)}
    return shipped


def shipped_root() -> Path:
    """Where a worker unpacks the files sent to it (one copy per content, shared by the workers of
    a machine and kept for later runs)."""
    import tempfile

    return Path(os.environ.get("NBP_RAY_FILES") or Path(tempfile.gettempdir()) / f"nbp-ray-files-{os.getuid()}")


def local_copy(entry: dict, send: str) -> str:
    """The path on this machine of the shipped ``entry`` (:func:`ship`): the driver's own where it
    holds the same bytes (``send`` "auto"), else the unpacked copy (fetched from the object store the
    first time on this machine)."""
    anchor = Path(entry["abs"]).parent
    if send == "auto" and all((anchor / rel).is_file() and _sha256(anchor / rel) == sha
                              for rel, sha in entry["files"].items()):
        return entry["abs"]
    folder = shipped_root() / entry["digest"]
    if not (folder / ".complete").exists():
        import ray

        blobs = ray.get(entry["ref"])
        tmp = folder.parent / f".{entry['digest']}.{os.getpid()}"
        for rel, data in blobs.items():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp / rel).write_bytes(data)
        (tmp / ".complete").write_text("")
        try:
            os.rename(tmp, folder)
        except OSError:  # another worker of this machine was first: its copy is the same
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)
    return str(folder / entry["name"])


# -- files a worker reads: the driver's paths, or their copies sent to its machine --------------------
_shipment: dict = {}


def install_shipment(shipped: dict, send: str = "auto") -> None:
    """A Ray worker's table of the files sent to it (:func:`ship`)."""
    _shipment.clear()
    _shipment.update({"entries": dict(shipped), "send": send, "paths": {}})


def worker_path(path: str) -> str:
    """Where a worker finds ``path`` (a scene, a checkpoint) the driver named: the path itself in a
    local pool, or on a Ray worker whose machine holds the same bytes there; else the copy sent
    through Ray's object store, unpacked once per machine."""
    entries = _shipment.get("entries") or {}
    if path not in entries:
        return path
    paths = _shipment["paths"]
    if path not in paths:
        paths[path] = local_copy(entries[path], _shipment["send"])
    return paths[path]


# -- the actors -----------------------------------------------------------------------------------
class RayWorker:
    """One worker: set up once, then ``run`` items one after the other. A setup that fails is
    reported by :meth:`ready` (its message), not by a dead actor's traceback."""

    def __init__(self, fn, initializer, initargs, send: str, shared: tuple[str, ...]):
        self.fn, self.send, self.problem, self.shipped = fn, send, None, None
        try:
            from nbp.errors import show_warnings_as_lines

            show_warnings_as_lines()
            missing = [p for p in shared if not os.path.exists(p)]
            if missing:
                import socket

                raise NbpError(f"the Ray worker on {socket.gethostname()} does not see {missing[0]}: this command "
                               "needs its folders at the same path on every machine of the cluster (a shared file "
                               "system, see docs/cluster.md)")
            if initializer is not None:
                initializer(*initargs)
        except NbpError as exc:
            self.problem = str(exc)

    def ready(self):
        return self.problem

    def run(self, item, shipped: dict):
        """``fn(item)``; ``shipped`` (:func:`ship`, the same with every item: object references in a
        restartable actor's constructor arguments would not outlive a restart) is read once."""
        key = sorted((k, v["digest"]) for k, v in shipped.items())
        if self.shipped != key:
            install_shipment(shipped, self.send)
            self.shipped = key
        return self.fn(item)


def _failed_with(ray, i: int, actor, running: dict) -> list[int]:
    """The indices of the items that a dead worker took down with it: ``i`` (one of them) and those
    of the others it held (``running``: ref -> (index, actor)) that give no result. An actor runs
    its items in order, so the first of them is the likeliest culprit; one that finished before the
    death gives its result and is left out. It is not always the culprit: the reply of an item that
    finished just before the death can be lost with the process, and that item fails too."""
    failed = [i]
    for ref, (j, holder) in running.items():
        if holder is actor and j != i:
            try:
                ray.get(ref, timeout=30)
            except Exception:  # died with the worker (or never came back)
                failed.append(j)
    return sorted(failed)


def ray_ordered_map(fn, items, workers: int, initializer, initargs, what: str, executor, describe, files):
    """:func:`nbp.workers.ordered_map` on Ray (see there)."""
    ray = connect(executor.address)
    from ray.exceptions import RayActorError, RayTaskError

    items = list(items)
    if not items:
        return
    workers = max(1, min(workers, len(items)))
    shipped = ship(files or {})
    actor_class = ray.remote(num_cpus=1, max_restarts=RETRIES, max_task_retries=RETRIES)(RayWorker)
    actors = [actor_class.remote(fn, initializer, initargs, executor.send, tuple(executor.shared))
              for _ in range(workers)]
    starting = {a.ready.remote(): a for a in actors}
    running: dict = {}  # object ref -> (item index, actor)
    queued = {id(a): 0 for a in actors}
    up: list = []
    done: dict = {}
    submitted = yielded = 0

    def name(i: int) -> str:
        return f" ({describe(items[i])})" if describe is not None else ""

    try:
        while yielded < len(items):
            if yielded in done:
                yield done.pop(yielded)
                yielded += 1
                continue
            for a in up:
                while submitted < len(items) and queued[id(a)] < DEPTH:
                    running[a.run.remote(items[submitted], shipped)] = (submitted, a)
                    queued[id(a)] += 1
                    submitted += 1
            finished, _ = ray.wait([*starting, *running], num_returns=1)
            ref = finished[0]
            if ref in starting:
                actor = starting.pop(ref)
                try:
                    problem = ray.get(ref)
                except RayActorError as exc:
                    problem = f"a Ray worker could not start for a {what}: {str(exc).splitlines()[0]}"
                if problem:
                    raise NbpError(problem)
                up.append(actor)
                continue
            i, actor = running.pop(ref)
            queued[id(actor)] -= 1
            try:
                done[i] = ray.get(ref)
            except RayTaskError as exc:
                cause = getattr(exc, "cause", None)
                if isinstance(cause, NbpError):
                    raise NbpError(str(cause)) from None
                raise
            except RayActorError:
                failed = _failed_with(ray, i, actor, running)
                during = f"a {what}{name(i)}" if len(failed) == 1 else (
                    f"one of {len(failed)} {what}s queued at it"
                    + (f" ({', '.join(describe(items[j]) for j in failed)})" if describe is not None else ""))
                raise NbpError(f"a Ray worker died during {during}, and again after {RETRIES} "
                               "restart(s) (a lost machine, killed, or out of memory?); run the same command again to "
                               "resume") from None
    finally:
        for a in actors:
            try:
                ray.kill(a, no_restart=True)
            except Exception:  # already gone
                pass
        sys.stdout.flush()
