"""Fresh processes for the docs and CLI tests without paying for ``import torch`` in each.

Every block of the README and the tutorials runs as its own process, as a reader's would, and the
CLI tests run ``ascent`` as a user does. Most of such a process's time here is the import of torch
(~3 s), paid again by every command. A
``Prewarmed`` server imports ascent, torch, gymnasium and numpy once, then forks a copy of
itself for each command: the copy takes the command's stdin, stdout and stderr, its working
directory, environment and argv, seeds its random modules anew, and runs the real ``ascent``
script (or a ``python -c`` body) as ``__main__``, with the interpreter's own exit sequence after.
Each command so starts from the same just-imported state that a new interpreter reaches, and
nothing one command does is seen by the next. A command whose environment differs from the
server's in anything read at import time (``PYTHON*``, ``TORCH_*``, the thread and library
variables) is run as a new interpreter instead, so the shortcut never changes what runs. The one
exception is ``PYTHONPATH`` (the server starts without one): a command's entries go on its
``sys.path`` where a new interpreter puts them, after the script's own folder, unless a folder in it
holds a module the server has already imported (it would shadow that module in a new interpreter),
and then the command is run as a new interpreter too.

The shims on ``PATH`` (``ascent``, and ``python`` for ``-c`` and script forms) are tiny stdlib-only
clients: they hand their three descriptors and the request over a Unix socket and exit with the
command's status. This module must stay stdlib-only at the top: the shims import it.
"""

from __future__ import annotations

import atexit
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

# variables read while the preimported modules load: a request that sets them differently than the
# server had them gets a real interpreter
_IMPORT_TIME = ("PYTHON", "TORCH", "OMP_", "MKL_", "KMP_", "OPENBLAS", "CUDA", "LD_", "NUMPY", "GYM")


# the server's answer that asks the client to run the command as a new interpreter after all
_RUN_IT_YOURSELF = 1 << 30


def _import_env(env: dict[str, str]) -> dict[str, str]:
    return {k: v for k, v in env.items() if k.startswith(_IMPORT_TIME) and k != "PYTHONPATH"}


def _server_env(socket_path: str) -> dict[str, str]:
    """The import-time environment the server at ``socket_path`` started with."""
    return json.loads(Path(socket_path + ".env").read_text())


def _recv_exactly(conn: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = conn.recv(n - len(data))
        if not chunk:
            raise EOFError
        data += chunk
    return data


# ---- the client side (the shims) -------------------------------------------------------------------------


def client(socket_path: str, real: str, kind: str, argv: list[str]) -> None:
    """Run ``argv`` (without argv[0]) through the server, or exec ``real`` where it cannot."""
    env = dict(os.environ)
    forms_ok = kind == "ascent" or (argv[:1] == ["-c"] and len(argv) >= 2) or (argv and not argv[0].startswith("-"))
    if not forms_ok or _import_env(env) != _server_env(socket_path):
        os.execv(real, [real, *argv])
    request = json.dumps({"kind": kind, "argv": argv, "cwd": os.getcwd(), "env": env}).encode()
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.connect(socket_path)
        socket.send_fds(s, [struct.pack("!Q", len(request))], [0, 1, 2])
        s.sendall(request)
        try:
            answer = _recv_exactly(s, 4)
        except EOFError:
            sys.exit(70)  # the server went away mid-command
    status = struct.unpack("!i", answer)[0]
    if status == _RUN_IT_YOURSELF:
        os.execv(real, [real, *argv])
    sys.exit(status)


# ---- the server side -------------------------------------------------------------------------------------


def _exit_status(e: SystemExit) -> int:
    """What the interpreter exits with for an uncaught SystemExit."""
    code = e.code
    if code is None:
        return 0
    if isinstance(code, int):
        return code & 0xFF
    print(code, file=sys.stderr)
    return 1


def _python_path(env: dict[str, str], cwd: str) -> list[str] | None:
    """The entries a new interpreter would put on ``sys.path`` for this environment's
    ``PYTHONPATH``, or None where one would shadow a module the server has imported already (or is
    a form not worth following: an empty entry means the working directory)."""
    entries = env.get("PYTHONPATH", "").split(os.pathsep) if env.get("PYTHONPATH") else []
    if any(not e for e in entries):
        return None
    import importlib.machinery

    imported = {name for name in sys.modules if "." not in name}
    suffixes = importlib.machinery.all_suffixes()  # .py, .pyc and the extension modules'
    for entry in entries:
        folder = os.path.join(cwd, entry)  # a relative entry is the command's directory's
        try:
            names = os.listdir(folder)
        except OSError:
            continue  # a folder that is not there adds nothing
        modules = {n[: -len(s)] for n in names for s in suffixes if n.endswith(s)}
        modules |= {n for n in names if os.path.isdir(os.path.join(folder, n))}  # packages, namespace ones too
        if imported & modules:
            return None
    return entries


def _command(request: dict, real_ascent: str) -> None:
    """In the forked copy: become the requested process, run it, exit as the interpreter would."""
    import builtins
    import importlib
    import random
    import threading
    import types

    os.chdir(request["cwd"])
    os.environ.clear()
    os.environ.update(request["env"])
    random.seed()  # a new interpreter draws its own seeds; copies of one server would share them
    if "numpy" in sys.modules:
        sys.modules["numpy"].random.seed()
    argv = request["argv"]
    if request["kind"] == "ascent":
        path, args, filename = real_ascent, argv, real_ascent
        source, sys.path[0] = Path(real_ascent).read_text(), str(Path(real_ascent).parent)
    elif argv[0] == "-c":
        path, args, filename = "-c", argv[2:], "<string>"
        source, sys.path[0] = argv[1], ""
    else:
        path, args, filename = argv[0], argv[1:], argv[0]
        source, sys.path[0] = Path(argv[0]).read_text(), str(Path(argv[0]).resolve().parent)
    sys.argv = [path, *args]
    sys.path[1:1] = [os.path.abspath(e) for e in request["python_path"]]  # where a new interpreter has them
    importlib.invalidate_caches()  # the folders may have changed since the server listed them
    main = types.ModuleType("__main__")
    main.__dict__["__builtins__"] = builtins
    if filename != "<string>":
        main.__file__ = filename
    sys.modules["__main__"] = main
    status = 0
    try:
        exec(compile(source, filename, "exec"), main.__dict__)
    except SystemExit as e:
        status = _exit_status(e)
    except BaseException:  # noqa: BLE001 - what the interpreter does with any uncaught exception
        kind, value, trace = sys.exc_info()
        assert value is not None and trace is not None
        value = value.with_traceback(trace.tb_next)  # from the block's own frame on
        sys.excepthook(kind, value, value.__traceback__)
        status = 1
    threading._shutdown()  # type: ignore[attr-defined]  # the interpreter's own exit sequence
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(status)


def serve(socket_path: str, real_ascent: str) -> None:
    import ascent.cli  # noqa: F401 - what every command imports, loaded once here
    import ascent.train  # noqa: F401 - and with it torch, gymnasium and numpy

    Path(socket_path + ".env").write_text(json.dumps(_import_env(dict(os.environ))))
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(socket_path)
    server.listen(16)
    signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # the waiters below are reaped as they exit
    print("ready", flush=True)
    devnull = os.open(os.devnull, os.O_RDWR)
    os.dup2(devnull, 1)  # the fixture's pipe is read once; the commands bring their own stdout
    os.close(devnull)  # (no descriptor of the server's own is left open in the commands)
    parent = os.getppid()
    server.settimeout(5.0)
    while True:
        try:
            conn, _ = server.accept()
        except TimeoutError:
            if os.getppid() != parent:  # the test worker that started it is gone: so is the need for it
                return
            continue
        conn.settimeout(None)
        try:
            header, fds, _, _ = socket.recv_fds(conn, 8, 3)
            request = json.loads(_recv_exactly(conn, struct.unpack("!Q", header)[0]))
        except (EOFError, OSError, ValueError, struct.error):
            conn.close()
            continue
        request["python_path"] = _python_path(request["env"], request["cwd"])
        sys.stdout.flush()
        sys.stderr.flush()
        if request["python_path"] is None:
            conn.sendall(struct.pack("!i", _RUN_IT_YOURSELF))
        elif os.fork() == 0:  # the waiter: runs the command in a child of its own, reports its status
            server.close()
            signal.signal(signal.SIGCHLD, signal.SIG_DFL)
            pid = os.fork()
            if pid == 0:
                conn.close()
                for target, fd in enumerate(fds):
                    os.dup2(fd, target)
                    os.close(fd)
                _command(request, real_ascent)
            for fd in fds:
                os.close(fd)
            _, status = os.waitpid(pid, 0)
            code = os.waitstatus_to_exitcode(status)
            try:
                conn.sendall(struct.pack("!i", code if code >= 0 else 128 - code))
            finally:
                os._exit(0)
        conn.close()
        for fd in fds:
            os.close(fd)


class Prewarmed:
    """A running server and the shims' folder to put first on ``PATH``."""

    _shared: Prewarmed | None = None

    @classmethod
    def shared(cls) -> Prewarmed:
        """This process's server, started anew when the process's own import-time environment has
        moved since (``ray.init`` sets ``PYTHONBREAKPOINT``, for one): the commands take that
        environment, and would otherwise all run as new interpreters."""
        server = cls._shared
        if server is None or not server.matches(dict(os.environ)) or server.proc.poll() is not None:
            if server is not None:
                server.close()
            server = cls._shared = cls()
            atexit.register(server.close)
        return server

    def matches(self, env: dict[str, str]) -> bool:
        return _server_env(self.socket) == _import_env(env)

    def __init__(self) -> None:
        self.dir = Path(tempfile.mkdtemp(prefix="prewarmed-"))
        self.socket = str(self.dir / "socket")
        self.bin = self.dir / "bin"
        self.bin.mkdir()
        tests = Path(__file__).resolve().parent
        real = {"ascent": str(Path(sys.executable).parent / "ascent"), "python": sys.executable}
        for kind, target in real.items():
            shim = self.bin / kind
            shim.write_text(f"#!{sys.executable} -S\nimport sys\nsys.path.insert(0, {str(tests)!r})\n"
                            f"import prewarmed\nprewarmed.client({self.socket!r}, {target!r}, {kind!r}, sys.argv[1:])\n")
            shim.chmod(0o755)
        # a process group of its own, for close() to kill with any command still running, but not a
        # session of its own: with the kernel's autogroup scheduling a new session is a new CPU group,
        # and a 2-thread torch command in it ran 3-5x slower beside the other test worker than the same
        # command started by the worker
        group = {"process_group": 0} if sys.version_info >= (3, 11) else {"preexec_fn": os.setpgrp}
        env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # each command brings its own
        self.proc = subprocess.Popen([sys.executable, str(tests / "prewarmed.py"), self.socket, real["ascent"]],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, env=env, **group)
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if line.strip() != b"ready":
            self.close()
            raise RuntimeError("the prewarmed server did not start")
        self.proc.stdout.close()

    def close(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)  # the server and any command still running
        except ProcessLookupError:
            pass
        self.proc.wait()
        shutil.rmtree(self.dir, ignore_errors=True)


if __name__ == "__main__":
    serve(sys.argv[1], sys.argv[2])
