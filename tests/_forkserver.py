"""``python -m torchmosaic.<app>`` for the tests, without paying for the imports each time.

Importing torch, scipy, Hydra and matplotlib takes several seconds of every command-line
run a test starts (the whole of a config error's run). This module keeps one server per
pytest process that has imported the entry points once (no computation: no thread pool
of torch has started), and forks it for each run, as ``multiprocessing``'s forkserver does
for its workers. The forked child is a process of its own, as ``subprocess`` gives: its
own arguments, environment, working folder, stdin (``/dev/null``), stdout and stderr
(files), and exit status, with Python's normal end (``atexit`` handlers, an uncaught
exception's traceback and exit status 1, ``SystemExit``'s code; a signal gives
``-signal`` as ``subprocess`` reports it).

What differs from a fresh ``python -m``: the modules the entry points import (torch,
Hydra, the package but not the entry points) are already in ``sys.modules``. Tests of what an entry point imports (tests/test_layout.py) and of the
installed wheel (tests/test_packaging.py) therefore start real interpreters, and
``TORCHMOSAIC_TEST_FORK=0`` makes every run here one too.

Use :func:`run` in place of ``subprocess.run`` and :func:`popen` in place of
``subprocess.Popen`` for ``[sys.executable, "-m", module, *args]``,
``[sys.executable, "-c", code, *args]`` or ``[sys.executable, "script.py", *args]``.
"""

from __future__ import annotations

import atexit
import gc
import json
import os
import select
import selectors
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: The entry points: the server imports what they import (nothing there computes at
#: import), then forgets the entry points themselves, so that a child runs its entry point
#: fresh as ``__main__``, as ``python -m`` does (with no other entry point loaded).
ENTRY_POINTS = ("torchmosaic.train", "torchmosaic.evaluate", "torchmosaic.play")


# ---- the server (``python -m tests._forkserver SOCKET``) -------------------------------

def _serve(address: str):
    """Accept launch requests; return the request in each forked child (never in the
    server, which exits when its stdin closes: the pytest process that started it)."""
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(address)
    listener.listen(64)
    wake_read, wake_write = os.pipe()
    os.set_blocking(wake_write, False)
    signal.signal(signal.SIGCHLD, lambda *args: None)
    signal.set_wakeup_fd(wake_write)
    selector = selectors.DefaultSelector()
    selector.register(listener, selectors.EVENT_READ, "accept")
    selector.register(wake_read, selectors.EVENT_READ, "child")
    selector.register(sys.stdin, selectors.EVENT_READ, "stdin")
    children: dict[int, socket.socket] = {}
    print("ready", flush=True)
    while True:
        for key, _ in selector.select():
            if key.data == "stdin":
                if not sys.stdin.buffer.read1(4096):
                    os._exit(0)
            elif key.data == "child":
                os.read(wake_read, 4096)
            else:
                conn, _ = listener.accept()
                request = json.loads(conn.makefile("r").readline())
                pid = os.fork()
                if pid == 0:                                        # the child
                    signal.set_wakeup_fd(-1)
                    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
                    for fd in (wake_read, wake_write):
                        os.close(fd)
                    for sock in (listener, conn, *children.values()):
                        sock.close()
                    selector.close()
                    return request
                conn.sendall(f"{pid}\n".encode())
                children[pid] = conn
        while children:                                             # reap the ended ones
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                break
            if pid == 0:
                break
            conn = children.pop(pid, None)
            if conn is not None:
                try:
                    conn.sendall(f"{os.waitstatus_to_exitcode(status)}\n".encode())
                except OSError:
                    pass
                conn.close()


def _become(request: dict) -> tuple[str, str]:
    """Turn the forked child into the requested process; return (kind, target)."""
    os.environ.clear()
    os.environ.update(request["env"])
    os.chdir(request["cwd"])
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)
    os.close(devnull)
    for fd, path in ((1, request["stdout"]), (2, request["stderr"])):
        handle = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(handle, fd)
        os.close(handle)
    sys.stdin = open(0, closefd=False)
    sys.stdout = open(1, "w", closefd=False)
    sys.stderr = open(2, "w", closefd=False)
    kind, target, args = request["kind"], request["target"], request["args"]
    # as the interpreter sets them: `-m` puts the working folder first on the path, `-c`
    # '', a script its own folder
    if kind == "-m":
        sys.path[0], sys.argv = os.getcwd(), ["-m", *args]
    elif kind == "-c":
        sys.path[0], sys.argv = "", ["-c", *args]
    else:
        sys.path[0], sys.argv = str(Path(target).resolve().parent), [target, *args]
    return kind, target


def _main():
    import runpy

    import torchmosaic

    for name in ENTRY_POINTS:
        __import__(name)
    for name in ENTRY_POINTS:
        del sys.modules[name]
        delattr(torchmosaic, name.rpartition(".")[2])
    gc.freeze()      # the imported objects: no collection touches their pages in a child
    request = _serve(sys.argv[1])
    kind, target = _become(request)
    if kind == "-m":
        runpy.run_module(target, run_name="__main__", alter_sys=True)
    elif kind == "-c":
        exec(compile(target, "<string>", "exec"), {"__name__": "__main__"})
    else:
        runpy.run_path(target, run_name="__main__")


# ---- the client ------------------------------------------------------------------------

def enabled() -> bool:
    return os.environ.get("TORCHMOSAIC_TEST_FORK", "1") not in ("0", "")


class _Server:
    """One server per pytest process, started on first use."""

    _lock = threading.Lock()
    _instance: _Server | None = None

    def __init__(self):
        self.folder = Path(tempfile.mkdtemp(prefix="torchmosaic-forkserver-"))
        atexit.register(shutil.rmtree, self.folder, ignore_errors=True)
        self.address = str(self.folder / "socket")
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
        self.proc = subprocess.Popen([sys.executable, "-m", "tests._forkserver", self.address],
                                     cwd=ROOT, env=env, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if line.strip() != "ready":
            raise RuntimeError(f"the test fork server did not start (said {line!r})")

    @classmethod
    def get(cls) -> _Server:
        with cls._lock:
            if cls._instance is None or cls._instance.proc.poll() is not None:
                cls._instance = cls()
            return cls._instance


class ForkedProcess:
    """The part of :class:`subprocess.Popen` the tests use (text mode, stdout/stderr
    captured to files)."""

    def __init__(self, cmd, cwd=None, env=None):
        cmd = [str(c) for c in cmd]
        if cmd[0] != sys.executable or len(cmd) < 2 or (
                cmd[1] not in ("-m", "-c") and not cmd[1].endswith(".py")):
            raise ValueError(f"not a `python -m`, `python -c` or `python script.py` "
                             f"command: {cmd[:3]}")
        server = _Server.get()
        self._files = Path(tempfile.mkdtemp(prefix="run-", dir=server.folder))
        self.args = cmd
        self.returncode = None
        script = cmd[1].endswith(".py")
        request = {"kind": "script" if script else cmd[1],
                   "target": cmd[1] if script else cmd[2], "args": cmd[2 if script else 3:],
                   "cwd": str(Path(cwd or os.getcwd()).resolve()),
                   "env": dict(os.environ if env is None else env),
                   "stdout": str(self._files / "stdout"), "stderr": str(self._files / "stderr")}
        self._conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._conn.connect(server.address)
        self._conn.sendall((json.dumps(request) + "\n").encode())
        self._received = b""
        self.pid = int(self._line(None))

    def _line(self, timeout) -> str | None:
        """The server's next line (the pid, then the exit status); None after ``timeout``."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while b"\n" not in self._received:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            if not select.select([self._conn], [], [], left)[0]:
                return None
            chunk = self._conn.recv(4096)
            if not chunk:
                raise RuntimeError("the test fork server went away")
            self._received += chunk
        line, _, self._received = self._received.partition(b"\n")
        return line.decode()

    def _collect(self, timeout):
        line = self._line(timeout)
        if line is None:
            return None
        self.returncode = int(line)
        self._conn.close()
        return self.returncode

    def poll(self):
        if self.returncode is None:
            self._collect(0.0)
        return self.returncode

    def wait(self, timeout=None):
        if self.returncode is None and self._collect(timeout) is None:
            raise subprocess.TimeoutExpired(self.args, timeout)
        return self.returncode

    def _read(self, name: str) -> str:
        path = self._files / name
        return path.read_text(encoding="utf-8", errors="replace") if path.exists() else ""

    def communicate(self, timeout=None):
        self.wait(timeout)
        return self._read("stdout"), self._read("stderr")

    @property
    def stderr(self):
        import io

        return io.StringIO(self._read("stderr"))

    def send_signal(self, signum):
        if self.returncode is None:
            os.kill(self.pid, signum)

    def terminate(self):
        self.send_signal(signal.SIGTERM)

    def kill(self):
        self.send_signal(signal.SIGKILL)


def popen(cmd, cwd=None, env=None):
    """``subprocess.Popen(cmd, cwd=cwd, env=env, stdout=DEVNULL, stderr=PIPE, text=True)``
    for a ``python -m`` / ``-c`` / script command (read stderr once it has ended)."""
    if not enabled():
        return subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True)
    return ForkedProcess(cmd, cwd=cwd, env=env)


def run(cmd, cwd=None, env=None, timeout=None, check=False) -> subprocess.CompletedProcess:
    """``subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True,
    timeout=timeout, check=check)`` for a ``python -m`` / ``-c`` / script command."""
    if not enabled():
        return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True,
                              timeout=timeout, check=check)
    proc = ForkedProcess(cmd, cwd=cwd, env=env)
    try:
        out, err = proc.communicate(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise
    done = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    if check:
        done.check_returncode()
    return done


if __name__ == "__main__":
    _main()
