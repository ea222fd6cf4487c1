"""A real Linux kernel with SocketCAN for machines that have none: user-mode Linux (UML).

The robot runs on SocketCAN, and SocketCAN needs a kernel with AF_CAN (``can``, ``can-raw``,
``can-bcm``) and, for a bench without hardware, ``vcan`` interfaces. Containers, CI runners
and many laptops have neither (and no privileges to load modules). Debian's
``user-mode-linux`` package is a Linux kernel that runs as an ordinary process -- no root on
the host, no KVM -- and ships the CAN stack as modules. Booted with the host's filesystem as its
root (``rootfstype=hostfs``), it sees this very checkout and virtual environment, so::

    ammr kernel run -- python -m pytest -m socketcan

runs the project's own tests on a real kernel with ``vcan0`` and ``vcan1`` up, and returns the
command's exit status. A boot takes about 2 s.

How a run works (:func:`run_in_kernel`): a run folder on the host holds a generated ``init``
script; the kernel is started with ``init=`` that script. The script mounts ``/proc``,
``/sys``, ``/dev/pts`` and a ``/dev/shm``, brings ``lo`` up, loads the CAN modules in
dependency order (``insmod``: no ``modprobe`` database is needed), creates the vcan
interfaces, then runs the command in the caller's working directory with the caller's
environment (written into the script), its stdout and stderr going to two files in the run
folder that the host streams to its own stdout and stderr while the kernel runs. The exit
status goes to a third file; the script then powers the kernel off. A kernel that dies
before writing it (a panic, the timeout) is a :class:`KernelError` with the console log's
tail.

The kernel's own timers are not a real machine's (UML schedules on the host's ``SIGALRM``
and runs one virtual CPU): timing figures taken inside it are labelled as such.
"""

from __future__ import annotations

import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from ammr.errors import AmmrError

__all__ = ["KernelError", "KernelInfo", "find_kernel", "run_in_kernel", "host_has_socketcan", "CAN_MODULES",
           "GUEST_MARKER", "last_rt_priority"]

#: The CAN stack's modules, in load order (``can-dev`` before the drivers that need it).
CAN_MODULES = (
    "net/can/can.ko",
    "net/can/can-raw.ko",
    "net/can/can-bcm.ko",
    "net/can/can-gw.ko",
    "drivers/net/can/dev/can-dev.ko",
    "drivers/net/can/vcan.ko",
    "drivers/net/can/vxcan.ko",
    "drivers/net/can/slcan/slcan.ko",
)
#: Set in the guest's environment: tests use it to know they run inside the project's kernel.
GUEST_MARKER = "AMMR_IN_KERNEL"
_KERNEL_NAME = "linux.uml"
_MODULE_ROOT = Path("/usr/lib/uml/modules")
# Never copied into the guest: they describe the host's session, not the command's.
_ENV_SKIP = frozenset({"_", "SHLVL", "OLDPWD", "PWD", "TERM_SESSION_ID", "SSH_AUTH_SOCK", "SSH_CONNECTION",
                       "SSH_CLIENT", "SSH_TTY", "DISPLAY", "WAYLAND_DISPLAY", "DBUS_SESSION_BUS_ADDRESS",
                       "XDG_RUNTIME_DIR"})


class KernelError(AmmrError):
    """The user-mode kernel is missing, would not boot, or died before the command finished."""


@dataclass(frozen=True, slots=True)
class KernelInfo:
    """Where the kernel and its modules are. ``missing_modules``: CAN modules not found."""

    binary: Path
    version: str
    module_dir: Path
    missing_modules: tuple[str, ...]

    def describe(self) -> str:
        mods = "all CAN modules present" if not self.missing_modules else \
            f"missing modules: {', '.join(self.missing_modules)}"
        return f"user-mode Linux {self.version} ({self.binary}); modules in {self.module_dir}; {mods}"


_INSTALL_HINT = ("install Debian's user-mode-linux package (and kmod, iproute2): "
                 "`apt-get install user-mode-linux kmod iproute2`")


def find_kernel(binary: str | os.PathLike[str] | None = None) -> KernelInfo:
    """Locate the UML kernel (``binary``, ``$AMMR_UML``, else ``linux.uml`` on PATH or in
    /usr/bin) and its module folder. Raises :class:`KernelError` saying how to install it."""
    candidates: list[str] = []
    if binary is not None:
        candidates.append(os.fspath(binary))
    elif os.environ.get("AMMR_UML"):
        candidates.append(os.environ["AMMR_UML"])
    else:
        found = shutil.which(_KERNEL_NAME) or (f"/usr/bin/{_KERNEL_NAME}" if os.path.exists(f"/usr/bin/{_KERNEL_NAME}")
                                               else None)
        if found:
            candidates.append(found)
    path = next((Path(c) for c in candidates if os.path.isfile(c) and os.access(c, os.X_OK)), None)
    if path is None:
        what = candidates[0] if candidates else "linux.uml"
        raise KernelError(f"no user-mode Linux kernel ({what} not found or not executable); {_INSTALL_HINT}",
                          field="kernel", value=what)
    versions = sorted(p for p in _MODULE_ROOT.iterdir() if p.is_dir()) if _MODULE_ROOT.is_dir() else []
    if not versions:
        raise KernelError(f"user-mode Linux has no module folder under {_MODULE_ROOT}; {_INSTALL_HINT}",
                          field="modules", value=str(_MODULE_ROOT))
    mod_dir = versions[-1]
    missing = tuple(m for m in CAN_MODULES if not (mod_dir / "kernel" / m).is_file())
    for tool in ("insmod", "ip"):
        if shutil.which(tool) is None and not any(os.path.exists(f"{d}/{tool}") for d in ("/sbin", "/usr/sbin",
                                                                                           "/bin", "/usr/bin")):
            raise KernelError(f"{tool} is needed inside the kernel and is not installed; {_INSTALL_HINT}",
                              field="tool", value=tool)
    return KernelInfo(path, mod_dir.name, mod_dir, missing)


def host_has_socketcan(channel: str | None = "vcan0") -> str | None:
    """None if this kernel has AF_CAN sockets (and ``channel`` exists, if given); else why not."""
    import socket

    af_can = getattr(socket, "AF_CAN", None)
    if af_can is None:
        return "this Python has no socket.AF_CAN (SocketCAN is Linux only)"
    try:
        s = socket.socket(af_can, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"the kernel has no AF_CAN sockets ({exc.strerror or exc})"
    try:
        if channel:
            s.bind((channel,))
    except OSError as exc:
        return f"no usable {channel} interface ({exc.strerror or exc})"
    finally:
        s.close()
    return None


def _init_script(run_dir: Path, info: KernelInfo, command: Sequence[str], cwd: str, env: Mapping[str, str],
                 vcan: Sequence[str]) -> str:
    q = shlex.quote
    lines = [
        "#!/bin/sh",
        "# generated by ammr.tools.kernel: PID 1 of a user-mode Linux run",
        "export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        f"R={q(str(run_dir))}",
        "fail() { echo \"$*\" >> \"$R/setup.log\"; echo 125 > \"$R/rc\"; poweroff -f; halt -f -p; exit 1; }",
        "mount -t proc proc /proc 2>/dev/null",
        "mount -t sysfs sysfs /sys 2>/dev/null",
        "mountpoint -q /dev || mount -t devtmpfs devtmpfs /dev 2>/dev/null",
        "mkdir -p /dev/pts /dev/shm",
        "mount -t devpts devpts /dev/pts -o mode=620,ptmxmode=666 2>/dev/null",
        "mount -t tmpfs shm /dev/shm 2>/dev/null",
        "[ -e /dev/ptmx ] || ln -s pts/ptmx /dev/ptmx",
        "ip link set lo up || fail 'ip link set lo up failed'",
        f"M={q(str(info.module_dir / 'kernel'))}",
    ]
    for mod in CAN_MODULES:
        if mod not in info.missing_modules:
            lines.append(f"insmod \"$M/{mod}\" 2>>\"$R/setup.log\" || fail 'insmod {mod} failed'")
    for ifname in vcan:
        lines.append(f"ip link add dev {q(ifname)} type vcan 2>>\"$R/setup.log\" && ip link set up {q(ifname)} "
                     f"|| fail 'cannot create {ifname}'")
    for key, val in sorted(env.items()):
        if key.isidentifier():
            lines.append(f"export {key}={q(val)}")
    lines += [
        f"export {GUEST_MARKER}=1",
        f"cd {q(cwd)} || fail 'cannot cd to {cwd}'",
        f"{' '.join(q(c) for c in command)} > \"$R/stdout\" 2> \"$R/stderr\" < /dev/null",
        "echo $? > \"$R/rc.tmp\" && mv \"$R/rc.tmp\" \"$R/rc\"",
        "sync",
        "poweroff -f 2>/dev/null; halt -f -p 2>/dev/null; exit 0",
    ]
    return "\n".join(lines) + "\n"


class _Tail(threading.Thread):
    """Copies a growing file to a stream until stopped (then drains what is left)."""

    def __init__(self, path: Path, out: IO[bytes]) -> None:
        super().__init__(name=f"ammr-kernel-tail-{path.name}", daemon=True)
        self.path, self.out = path, out
        self.done = threading.Event()

    def run(self) -> None:
        fh = None
        while True:
            if fh is None and self.path.exists():
                fh = open(self.path, "rb")
            if fh is not None:
                chunk = fh.read(65536)
                if chunk:
                    self.out.write(chunk)
                    self.out.flush()
                    continue
            if self.done.is_set():
                if fh is not None:
                    rest = fh.read()
                    if rest:
                        self.out.write(rest)
                        self.out.flush()
                    fh.close()
                return
            time.sleep(0.05)


def run_in_kernel(command: Sequence[str], *, vcan: Sequence[str] = ("vcan0", "vcan1"), mem: str = "1536M",
                  timeout_s: float | None = None, cwd: str | os.PathLike[str] | None = None,
                  env: Mapping[str, str] | None = None, stdout: IO[bytes] | None = None,
                  stderr: IO[bytes] | None = None, kernel: str | os.PathLike[str] | None = None,
                  keep_run_dir: bool = False, rt_priority: int | None = None) -> int:
    """Boot the user-mode kernel, run ``command`` in it (see the module docstring) and return
    its exit status. Output is streamed to ``stdout``/``stderr`` (binary streams; default this
    process's). ``timeout_s``: the whole run, boot included (the kernel is killed then and
    :class:`KernelError` raised). ``env``: the guest's environment (default this process's).

    ``rt_priority`` (1-99): run the kernel's host processes under ``SCHED_FIFO`` at that
    priority where this process may (root or CAP_SYS_NICE; otherwise it runs as usual, and
    :func:`last_rt_priority` says so). Why: the guest has one virtual CPU and its timers are the
    host's signals; on a busy host every time slice another process takes is a stall of the whole
    guest (measured: wake-up overshoot p50 2.6 ms -> 0.25 ms under host load). The guest idles in
    host sleeps, and the host's real-time throttling (``sched_rt_runtime_us``) keeps a share of
    the CPU for everything else.
    """
    global _last_rt
    if rt_priority is not None and not 1 <= rt_priority <= 99:
        raise KernelError(f"rt_priority {rt_priority!r} is out of range: SCHED_FIFO priorities are 1..99",
                          field="rt_priority", value=rt_priority)
    if not command:
        raise KernelError("no command to run in the kernel", field="command", value=list(command))
    for ifname in vcan:
        if not ifname or len(ifname) > 15 or not all(c.isalnum() or c in "_-." for c in ifname):
            raise KernelError(f"vcan interface name {ifname!r} is not a valid interface name", field="vcan",
                              value=ifname)
    info = find_kernel(kernel)
    _precompile_checkout()
    out = stdout if stdout is not None else sys.stdout.buffer
    err = stderr if stderr is not None else sys.stderr.buffer
    environ = dict(os.environ if env is None else env)
    for k in list(environ):
        if k in _ENV_SKIP:
            del environ[k]
    environ.setdefault("PYTHONUNBUFFERED", "1")   # the output goes through files: stream it as it comes
    work = os.path.abspath(os.fspath(cwd) if cwd is not None else os.getcwd())
    # The run folder must be visible from the guest at the same path: anywhere on the host's
    # filesystem is (hostfs root = /), but not a tmpfs the guest mounts over (/dev/shm).
    base = os.environ.get("AMMR_KERNEL_RUNDIR") or tempfile.gettempdir()
    run_dir = Path(tempfile.mkdtemp(prefix="ammr-kernel-", dir=base))
    init = run_dir / "init"
    init.write_text(_init_script(run_dir, info, list(command), work, environ, list(vcan)))
    init.chmod(0o755)
    console = open(run_dir / "console.log", "wb")
    tails = [_Tail(run_dir / "stdout", out), _Tail(run_dir / "stderr", err)]
    args = [str(info.binary), f"mem={mem}", "rootfstype=hostfs", "rootflags=/", "rw", f"init={init}",
            "con0=null,fd:1", "con=null", "ssl=null", "quiet", f"umid=ammr-{os.getpid()}-{run_dir.name[-8:]}"]
    # UML keeps its memory in a file under TMPDIR and its control socket under ~/.uml.
    uml_env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "HOME": str(run_dir),
               "TMPDIR": "/dev/shm" if os.access("/dev/shm", os.W_OK) else tempfile.gettempdir()}
    _last_rt = None
    if rt_priority is not None:
        try:   # probed in a child, so that a refusal is reported instead of failing the kernel's start
            probe = subprocess.run(["/bin/true"], preexec_fn=lambda: _set_fifo(rt_priority), check=False)
            _last_rt = rt_priority if probe.returncode == 0 else None
        except (OSError, subprocess.SubprocessError, AttributeError):
            _last_rt = None
    fifo = _last_rt
    try:
        proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=console, stderr=subprocess.STDOUT,
                                env=uml_env, start_new_session=True,
                                preexec_fn=(lambda: _set_fifo(fifo)) if fifo is not None else None)
    except OSError as exc:
        console.close()
        raise KernelError(f"cannot start {info.binary}: {exc}", field="kernel", value=str(info.binary)) from exc
    for t in tails:
        t.start()
    timed_out = False
    try:
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            timed_out = True
        except KeyboardInterrupt:
            _kill(proc)
            raise
    finally:
        if proc.poll() is None:
            _kill(proc)
        for t in tails:
            t.done.set()
        for t in tails:
            t.join(5.0)
        console.close()
    rc_file = run_dir / "rc"
    try:
        if timed_out:
            raise KernelError(f"the command did not finish within {timeout_s} s in the kernel (killed): "
                              f"{shlex.join(command)}", field="timeout_s", value=timeout_s)
        if not rc_file.exists():
            tail = _tail_text(run_dir / "console.log") + _tail_text(run_dir / "setup.log")
            raise KernelError(f"the kernel stopped before the command finished (exit {proc.returncode}); console:\n"
                              f"{tail}", field="kernel", value=str(info.binary))
        rc = int(rc_file.read_text().strip() or "1")
        if rc == 125 and (run_dir / "setup.log").exists():
            raise KernelError(f"setting up the kernel failed: {_tail_text(run_dir / 'setup.log')}", field="kernel",
                              value=str(info.binary))
        return rc
    finally:
        if not keep_run_dir:
            shutil.rmtree(run_dir, ignore_errors=True)


_last_rt: int | None = None


def _precompile_checkout() -> None:
    """Byte-compile this checkout's sources on the host before the guest imports them.

    Why: an editable install leaves the project's modules uncompiled, and where
    PYTHONDONTWRITEBYTECODE is set (containers, CI images) no process ever writes their
    ``.pyc``; every Python process in the guest then compiles ~190 modules from source, where
    each of its file system calls is a ptrace round trip (measured: ``ammr plant`` ready in
    4.7 s -> 3.8 s). Compiling here takes a fraction of a second and nothing once up to date;
    the files go where Python looks anyway (``__pycache__``, ignored by git).
    """
    import compileall
    import re

    import ammr

    root = Path(ammr.__file__).resolve().parent.parent
    if not (root / "pyproject.toml").is_file():     # an installed wheel: pip compiled it already
        return
    skip = re.compile(r"[/\\](\.venv[^/\\]*|\.git|build|dist|out|node_modules)([/\\]|$)")
    try:
        compileall.compile_dir(str(root), quiet=2, rx=skip, workers=1)
    except OSError:      # a read-only checkout: the guest compiles as before
        pass


def last_rt_priority() -> int | None:
    """The SCHED_FIFO priority the last :func:`run_in_kernel` ran at (None: normal scheduling)."""
    return _last_rt


def _set_fifo(priority: int) -> None:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


def _kill(proc: subprocess.Popen) -> None:
    # UML's CPU and helper threads are host processes of its session: end them all.
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    try:
        proc.wait(5.0)
    except subprocess.TimeoutExpired:  # pragma: no cover
        pass


def _tail_text(path: Path, n: int = 2000) -> str:
    try:
        data = path.read_bytes()
    except OSError:
        return ""
    return data[-n:].decode("utf-8", "replace")
