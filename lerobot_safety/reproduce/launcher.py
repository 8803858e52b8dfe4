"""Start a study's processes without paying LeRobot's imports each time: a launcher process imports LeRobot, torch
and the study modules once, then forks one child per request.

A stage's worker process (:mod:`lerobot_safety.reproduce.worker`) and each ``lerobot-train`` it starts used to be a
fresh interpreter, and importing LeRobot (``lerobot.envs.configs`` pulls in transformers, diffusers and datasets)
costs about 14 s of CPU before the first line of work. A child forked from the launcher starts in a fraction of a
second and then runs exactly the code the fresh process ran: the worker's ``main`` or LeRobot's own ``lerobot-train``
entry point (``lerobot.scripts.lerobot_train:main``, the console script's function) with the same ``sys.argv``.

What the child gets, so that it computes what a fresh process would:
- the caller's environment (:func:`stage_env`). Libraries read some variables only when they are imported
  (``OMP_NUM_THREADS`` for the thread pools, ``HF_HUB_OFFLINE``, ``MUJOCO_GL``; :data:`STARTUP_PREFIXES`), and
  the launcher has imported them already: a caller whose values of these differ from the launcher's starts a
  plain subprocess instead, as before, and says which variables differ. Variables that the launcher's own imports
  set (``cv2`` sets ``LD_LIBRARY_PATH``) keep the launcher's value, as they would in a fresh process;
- the caller's working directory and ``sys.argv``, and its stdout / stderr (or a pipe of the caller's), passed
  as file descriptors over a Unix socket;
- a normal end: non-daemon threads are joined and the ``atexit`` handlers run (multiprocessing's among them, which
  stops data-loader workers) before the exit status goes back through a pipe. A child that dies without one
  (a signal) is reported as failed.

The launcher itself is single-threaded apart from the BLAS pools and pyarrow's jemalloc thread, which handle a fork
through ``pthread_atfork``; it never computes anything, so no lock is held when it forks.
"""

from __future__ import annotations

import atexit
import importlib
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import traceback
import warnings
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

ADDRESS_VAR = "LEROBOT_SAFETY_LAUNCHER"  # the socket of the launcher serving this process's children, if any
# What a stage's processes always import: LeRobot's training entry point and every installed LeRobot plugin
# (``lerobot-train`` registers them first thing), i.e. our policy types and envs.
DEFAULT_PRELOAD = ("lerobot.scripts.lerobot_train", "lerobot.utils.import_utils:register_third_party_plugins",
                   "lerobot_safety.reproduce.worker", "lerobot_safety.reproduce.studies")
_HEADER = struct.Struct("!Q")
_PARENT_POLL_S = 2.0  # how often an idle launcher checks that the process that started it is still there
_REQUEST_TIMEOUT_S = 30.0  # a caller that connects must send its request within this time
_READY = "ready "  # then the JSON of the launcher's environment after its imports


def _differences(a: Mapping[str, str], b: Mapping[str, str]) -> set[str]:
    return {k for k in set(a) | set(b) if a.get(k) != b.get(k)}


# Variables read when the interpreter starts or when the preloaded libraries are imported (thread pools, Hub and
# dataset paths and offline switches, the MuJoCo GL backend, the dynamic loader): a child of the launcher cannot
# take another value of these from its caller. Every other variable is the caller's own.
STARTUP_PREFIXES = ("PYTHON", "LD_", "OMP_", "MKL_", "OPENBLAS_", "GOTO", "KMP_", "HF_", "HUGGINGFACE", "TRANSFORMERS",
                    "DIFFUSERS", "TORCH", "PYTORCH", "CUDA", "NVIDIA", "MUJOCO", "PYOPENGL", "EGL", "LEROBOT",
                    "WANDB", "TOKENIZERS")


def env_mismatch(env: Mapping[str, str], served: Mapping[str, str], set_by_imports: Iterable[str]) -> set[str]:
    """The start-up variables (:data:`STARTUP_PREFIXES`) in which ``env`` differs from a launcher's environment
    ``served``, apart from those its imports set (``cv2`` sets ``LD_LIBRARY_PATH``, say): those a fresh process
    would set the same way once it had imported the same modules, whatever the caller has imported so far."""
    return {k for k in _differences(env, served) - set(set_by_imports) if k.startswith(STARTUP_PREFIXES)}


def stage_env(environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment of a stage's processes (a worker, a ``lerobot-train``): the caller's, offline (nothing may
    download at run time), no wandb, and torch limited to half the cores unless the user set ``OMP_NUM_THREADS``
    (torch's default of every core, with a data-loader worker beside it, oversubscribes small machines; the
    README's "Design notes" give the measurement)."""
    env = dict(os.environ if environ is None else environ)
    env.update({"HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "WANDB_MODE": "disabled"})
    env.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 2) // 2)))
    return env


class LauncherError(RuntimeError):
    """The launcher could not start or could not take a request."""


class _Client:
    """Sends requests to the launcher listening at ``address``."""

    def __init__(self, address: str, set_by_imports: Iterable[str] = ()):
        self.address = address
        self.set_by_imports = set(set_by_imports)  # passed on to the children (see :func:`env_mismatch`)

    def start(self, target: str, argv: list[str], *, stdout: int | None = None, stderr: int | None = None,
              env: Mapping[str, str] | None = None) -> int:
        """Fork a child that runs ``target`` (``"module:function"``, called without arguments, reading ``sys.argv``)
        with ``sys.argv = argv``, this process's working directory, ``env`` (default: :func:`stage_env`; the
        variables the launcher's imports set keep their value there) and ``stdout`` / ``stderr`` file descriptors
        (default: this process's; the child has its own copies once this returns). Returns the handle that
        :meth:`wait` takes."""
        status_r, status_w = os.pipe()
        try:
            payload = json.dumps({"target": target, "argv": argv, "cwd": os.getcwd(),
                                  "env": stage_env() if env is None else dict(env),
                                  "set_by_imports": sorted(self.set_by_imports)}).encode()
            fds = [status_w, 1 if stdout is None else stdout, 2 if stderr is None else stderr]
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as conn:
                conn.connect(self.address)
                socket.send_fds(conn, [_HEADER.pack(len(payload))], fds)
                conn.sendall(payload)
                conn.recv(1)  # the launcher has forked (or dropped the request): the descriptors are its now
        except OSError as e:
            os.close(status_r)
            raise LauncherError(f"the launcher at {self.address} did not take the request: {e}") from e
        finally:
            os.close(status_w)
        return status_r

    @staticmethod
    def wait(handle: int) -> int:
        """Block until the child of :meth:`start` ends; its exit status (1 when it raised, -1 when it ended without
        one, e.g. killed by a signal)."""
        with os.fdopen(handle, "rb") as status:
            reply = status.read().strip()
        return int(reply) if reply else -1

    def call(self, target: str, argv: list[str], *, stdout: int | None = None, stderr: int | None = None,
             env: Mapping[str, str] | None = None) -> int:
        """:meth:`start` and :meth:`wait`."""
        return self.wait(self.start(target, argv, stdout=stdout, stderr=stderr, env=env))


class Launcher(_Client):
    """A launcher process (:func:`serve`) started with ``stage_env(env)``; :meth:`call` forks a child of it. Safe to
    call from several threads."""

    def __init__(self, preload: Iterable[str] = DEFAULT_PRELOAD, env: Mapping[str, str] | None = None):
        self.folder = Path(tempfile.mkdtemp(prefix="lerobot-safety-launcher-"))
        super().__init__(str(self.folder / "socket"))
        self.env = {**stage_env(env), ADDRESS_VAR: self.address}
        self._proc = subprocess.Popen([sys.executable, "-m", "lerobot_safety.reproduce.launcher", self.address,
                                       *preload], stdout=subprocess.PIPE, env=self.env)
        self._ready: bool | None = None
        self._lock = threading.Lock()

    def ready(self) -> bool:
        """Whether the launcher is serving; the first call waits until it has imported its modules."""
        with self._lock:
            if self._ready is None:
                assert self._proc.stdout is not None
                line = self._proc.stdout.readline().decode()
                self._ready = line.startswith(_READY)
                if self._ready:
                    self.set_by_imports = _differences(self.env, json.loads(line[len(_READY):]))
                self._proc.stdout.close()
                if not self._ready:
                    print(f"lerobot_safety: the launcher failed to start (exit {self._proc.wait()}); stages start "
                          "plain processes instead", file=sys.stderr)
            return self._ready and self._proc.poll() is None

    def mismatch(self, env: Mapping[str, str]) -> set[str]:
        """The variables that keep a child of this launcher from running in ``env`` (see :func:`env_mismatch`)."""
        return env_mismatch(env, self.env, self.set_by_imports) if self.ready() else set()

    def start(self, target: str, argv: list[str], *, stdout: int | None = None, stderr: int | None = None,
              env: Mapping[str, str] | None = None) -> int:
        if not self.ready():
            raise LauncherError("the launcher process is not running (see its error above)")
        return super().start(target, argv, stdout=stdout, stderr=stderr, env=env)

    def close(self) -> None:
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        if self._proc.stdout is not None and not self._proc.stdout.closed:
            self._proc.stdout.close()
        shutil.rmtree(self.folder, ignore_errors=True)


_current: Launcher | None = None  # the launcher :func:`serving` started in this process
# In a launcher's child: the environment its launcher serves (after its imports), and the variables they set.
_served_env: dict[str, str] | None = None
_set_by_imports: set[str] = set()
_warned: set[frozenset[str]] = set()


def current(env: Mapping[str, str]) -> _Client | None:
    """Where a child in ``env`` can start from this process, if anywhere: the launcher :func:`serving` started
    here, or, in a launcher's child, its own launcher (a ``lerobot-train`` that a worker stage starts)."""
    if _current is not None:
        if not _current.ready():
            return None
        differ = _current.mismatch(env)
        client: _Client | None = _current
    elif _served_env is not None:
        differ = env_mismatch(env, _served_env, _set_by_imports)
        client = _Client(_served_env[ADDRESS_VAR], _set_by_imports)
    else:
        return None
    if differ:
        if frozenset(differ) not in _warned:
            _warned.add(frozenset(differ))
            print(f"lerobot_safety: the environment differs from the launcher's in {sorted(differ)}; starting a "
                  "plain process instead", file=sys.stderr)
        return None
    return client


@contextmanager
def serving(preload: Iterable[str] = DEFAULT_PRELOAD) -> Iterator[Launcher | None]:
    """A launcher for the processes that the block starts; meanwhile this process's environment names its socket
    (so that the block's :func:`stage_env` is the launcher's). Inside another ``serving`` block or a launcher's
    child, nothing new starts."""
    global _current
    if _current is not None or _served_env is not None:
        yield _current
        return
    launcher = Launcher(preload)
    before = os.environ.get(ADDRESS_VAR)
    os.environ[ADDRESS_VAR] = launcher.address
    _current = launcher
    try:
        yield launcher
    finally:
        _current = None
        if before is None:
            os.environ.pop(ADDRESS_VAR, None)
        else:
            os.environ[ADDRESS_VAR] = before
        launcher.close()


# ------------------------------------------------------------------------------------------ the launcher process
def _resolve(spec: str):
    module, _, function = spec.partition(":")
    obj = importlib.import_module(module)
    return getattr(obj, function) if function else obj


def _recv_exact(conn: socket.socket, size: int) -> bytes:
    data = b""
    while len(data) < size:
        chunk = conn.recv(size - len(data))
        if not chunk:
            raise ConnectionError("the request ended early")
        data += chunk
    return data


def serve(address: str, preload: list[str]) -> None:
    """The launcher process: import ``preload`` (``module`` or ``module:function`` to call once), say ready on
    stdout, then fork a child per request until terminated or until the process that started it is gone (a killed
    ``reproduce`` leaves no launcher behind; children already started run on, as subprocesses would)."""
    global _served_env
    parent = os.getppid()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C stops the children and the parent, which stops this one
    for spec in preload:
        obj = _resolve(spec)
        if ":" in spec:
            obj()
    _served_env = dict(os.environ)  # after the imports: what a fresh process reaches too once it has made them
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(address)
    server.listen(16)
    server.settimeout(_PARENT_POLL_S)
    signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # the kernel reaps the children; their status comes by pipe
    signal.signal(signal.SIGTERM, lambda *_: os._exit(0))
    sys.stdout.write(_READY + json.dumps(_served_env) + "\n")
    sys.stdout.flush()
    os.dup2(os.open(os.devnull, os.O_WRONLY), 1)
    while True:
        try:
            conn, _ = server.accept()
        except TimeoutError:
            if os.getppid() != parent:
                os._exit(0)
            continue
        conn.settimeout(_REQUEST_TIMEOUT_S)
        fds: list[int] = []
        try:
            header, fds, _, _ = socket.recv_fds(conn, _HEADER.size, 3)
            header += _recv_exact(conn, _HEADER.size - len(header))
            request = json.loads(_recv_exact(conn, _HEADER.unpack(header)[0]))
            if len(fds) != 3:
                raise ConnectionError(f"the request passed {len(fds)} file descriptors, not 3")
        except (OSError, ValueError) as e:
            print(f"launcher: bad request ({e})", file=sys.stderr)
            for fd in fds:
                os.close(fd)
            conn.close()
            continue
        with warnings.catch_warnings():
            # Python warns on fork() in a process with threads; the launcher's are the BLAS pools' and jemalloc's,
            # idle, and fork-safe through their pthread_atfork handlers (see the module docstring).
            warnings.simplefilter("ignore", DeprecationWarning)
            pid = os.fork()
        if pid == 0:
            server.close()
            conn.close()
            _child(request, *fds)  # never returns
        for fd in fds:
            os.close(fd)
        try:
            conn.sendall(b"k")  # forked: the caller may close its descriptors
        except OSError:
            pass  # the caller has gone; the child runs anyway, as a started process would
        conn.close()


def _child(request: dict, status: int, stdout: int, stderr: int) -> None:
    global _set_by_imports
    _set_by_imports = set(request["set_by_imports"])
    assert _served_env is not None
    os.environ.clear()
    os.environ.update({k: v for k, v in request["env"].items() if k not in _set_by_imports})
    os.environ.update({k: _served_env[k] for k in _set_by_imports if k in _served_env})
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)  # the child waits for its own subprocesses
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    os.dup2(stdout, 1)
    os.dup2(stderr, 2)
    for fd in {stdout, stderr} - {1, 2}:
        os.close(fd)
    os.set_inheritable(status, False)
    code = 1
    try:
        os.chdir(request["cwd"])
        sys.argv = list(request["argv"])
        result = _resolve(request["target"])()
        code = result if isinstance(result, int) else 0
    except SystemExit as e:
        if isinstance(e.code, str):
            print(e.code, file=sys.stderr)
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:  # noqa: BLE001  (a fresh process would print it and exit 1)
        traceback.print_exc()
    try:
        for thread in threading.enumerate():
            if thread is not threading.main_thread() and not thread.daemon:
                thread.join()
        atexit._run_exitfuncs()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os.write(status, f"{code}\n".encode())
        os._exit(code)


if __name__ == "__main__":
    # The module itself, not this ``__main__`` copy, keeps the served environment, so that its children's
    # ``current()`` (imported as lerobot_safety.reproduce.launcher) finds it.
    importlib.import_module("lerobot_safety.reproduce.launcher").serve(sys.argv[1], sys.argv[2:])
