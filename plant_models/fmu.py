"""Wheel drives as an FMI 2.0 Co-Simulation FMU (fmpy), interchangeable with the native model.

Two things live here:

- :func:`build_wheel_fmu` builds the project's own FMU, ``ammr_wheel_drive.fmu``, from the C
  source in ``fmu_src/`` (one wheel; the same equations as :mod:`.physics.drive`), and
- :class:`FmuDrive`, the :class:`~ammr.plant_models.physics.drive.DriveModel` for four wheels
  backed by ``n`` instances of any FMU that satisfies the variable contract (the project's, or a
  user's passed with ``ammr plant --wheel-fmu PATH``).

The variable contract (``fmu_src/README.md`` says the same for FMU authors): FMI 2.0 with
Co-Simulation; Real inputs ``speed_target_rad_s`` [rad/s] and ``load_nm`` [N*m]; Real outputs
``speed_rad_s`` [rad/s] and ``current_a`` [A]. Optional Real parameters ``time_constant_s``,
``max_accel_rad_s2``, ``inertia_kg_m2`` and ``nm_per_a`` (= Kt * gear ratio) are set from the
robot file when the FMU has them (causality ``parameter``); an FMU without them keeps its own
values, which is not an error (:attr:`FmuDrive.parameters_set` says which were set).

Where the build happens: **on first use, cached, and in the tests** — not during install. The
distribution is a pure-Python wheel; compiling at install time would make it
platform-specific, make the whole install fail where there is no C compiler although the FMU
is an optional plant, and an editable install would never notice an edited source. Instead
the FMU is keyed by a SHA-256 over everything that goes into it (sources, the FMI headers,
the compiler command, the platform) and cached as ``<cache>/ammr_wheel_drive-<hash>.fmu``, so
it is built exactly once per change, in ~0.1 s; the C sources ship as package data so a
non-editable install can build it too. The cache is ``$XDG_CACHE_HOME/ammr-hil/fmu`` (default
``~/.cache/ammr-hil/fmu``) unless a directory is given. The tests build into a temporary
directory so they always exercise the compiler.

Compiler: plain ``gcc`` (or ``$CC``) rather than fmpy's helper. fmpy 0.3.x no longer has
``fmpy.util.compile_platform_binary``; its replacement, ``fmpy.build.build_platform_binary``,
drives CMake (not a dependency of this project), configures a project on every build and runs
the compiler with ``subprocess.check_call``, so its diagnostics cannot go into the error we
raise. One ``gcc`` call against fmpy's own FMI headers (``fmpy/c-code``) does the same job and
lets :class:`~ammr.errors.FmuError` carry the compiler output.

Lifecycle: :class:`FmuDrive` owns native instances and an extracted copy of the FMU; call
:meth:`FmuDrive.close` (or use it as a context manager) to terminate and free them. There is
deliberately no ``__del__``: freeing native instances from the garbage collector, at an
arbitrary time and in an arbitrary thread, is how FMU hosts crash at exit.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Sequence
from xml.etree import ElementTree

from ammr.errors import FmuError, InputError
from ammr.firmware_spec.robot import DriveSpec, EncoderSpec

__all__ = [
    "FMU_SRC_DIR",
    "MODEL_IDENTIFIER",
    "INPUTS",
    "OUTPUTS",
    "PARAMETERS",
    "build_wheel_fmu",
    "default_cache_dir",
    "FmuDrive",
]

FMU_SRC_DIR = Path(__file__).resolve().parent / "fmu_src"
"""The FMU's sources: ``modelDescription.xml`` and the C file(s) it lists."""

MODEL_IDENTIFIER = "ammr_wheel_drive"

INPUTS = ("speed_target_rad_s", "load_nm")
OUTPUTS = ("speed_rad_s", "current_a")
PARAMETERS = ("time_constant_s", "max_accel_rad_s2", "inertia_kg_m2", "nm_per_a")

_C_SOURCES = ("ammr_wheel_drive.c",)
_FMI_HEADERS = ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h")
# -ffp-contract=off: no fused multiply-add (gcc contracts by default on ARM in GNU modes),
# so the FMU rounds exactly like the Python model. -fvisibility=hidden: export only the FMI
# API (the header marks it default visibility).
_CFLAGS = (
    "-std=c99", "-O2", "-Wall", "-Wextra", "-fPIC", "-shared",
    "-ffp-contract=off", "-fvisibility=hidden",
)

_FMI_OK_OR_WARNING = 1  # fmi2Status: 0 OK, 1 Warning, 2 Discard, 3 Error, 4 Fatal
_LOG_LEVELS = (logging.DEBUG, logging.WARNING, logging.WARNING, logging.ERROR, logging.CRITICAL, logging.INFO)

_log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------
# Building the project's FMU


def default_cache_dir() -> Path:
    """Where :func:`build_wheel_fmu` caches the FMU unless told otherwise."""
    base = os.environ.get("XDG_CACHE_HOME")
    if not base:
        try:
            base = str(Path.home() / ".cache")
        except RuntimeError:  # no home directory (a bare CI container)
            base = tempfile.gettempdir()
    return Path(base) / "ammr-hil" / "fmu"


def _fmi_include_dir() -> Path:
    import fmpy

    inc = Path(fmpy.__file__).resolve().parent / "c-code"
    missing = [h for h in _FMI_HEADERS if not (inc / h).is_file()]
    if missing:
        raise FmuError(
            f"the FMI 2.0 headers that fmpy ships are missing from {inc}: {', '.join(missing)} "
            f"(reinstall fmpy)", field="fmi_headers", value=str(inc),
        )
    return inc


def _compiler() -> list[str]:
    cc = shlex.split(os.environ.get("CC") or "gcc")
    if not cc or shutil.which(cc[0]) is None:
        raise FmuError(
            f"cannot build the wheel-drive FMU: C compiler {cc[0] if cc else '(empty $CC)'!r} "
            f"not found on PATH (install gcc, set $CC, or pass a prebuilt FMU)",
            field="CC", value=os.environ.get("CC") or "gcc",
        )
    return cc


def build_wheel_fmu(out_dir: Path | str | None = None, *, force: bool = False) -> Path:
    """Build (or find in the cache) the project's wheel-drive FMU and return its path.

    ``out_dir`` defaults to :func:`default_cache_dir`. The file name carries a hash of
    everything that goes into the build, so a changed source (or compiler, or fmpy's headers)
    gives a new FMU; ``force`` rebuilds even when a matching one exists. The write is atomic
    (temporary file, then rename), so concurrent builds into one directory are safe.

    Raises :class:`~ammr.errors.FmuError` when the compiler is missing, the sources are
    missing, or compilation fails (with the compiler's output).
    """
    import fmpy

    src = FMU_SRC_DIR
    inputs = ["modelDescription.xml", *_C_SOURCES]
    missing = [name for name in inputs if not (src / name).is_file()]
    if missing:
        raise FmuError(
            f"cannot build the wheel-drive FMU: {', '.join(missing)} missing from {src} "
            f"(the package data was not installed?)", field="fmu_src", value=str(src),
        )
    inc = _fmi_include_dir()
    cc = _compiler()

    digest = hashlib.sha256()
    for name in inputs:
        digest.update(name.encode() + b"\0" + (src / name).read_bytes() + b"\0")
    for name in _FMI_HEADERS:
        digest.update(name.encode() + b"\0" + (inc / name).read_bytes() + b"\0")
    digest.update(repr((cc, _CFLAGS, fmpy.platform, sys.platform)).encode())

    out = Path(out_dir) if out_dir is not None else default_cache_dir()
    target = out / f"{MODEL_IDENTIFIER}-{digest.hexdigest()[:16]}.fmu"
    if target.is_file() and not force:
        return target
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise FmuError(
            f"cannot create the FMU directory {out}: {e.strerror}", field="out_dir", value=str(out)
        ) from e

    with tempfile.TemporaryDirectory(prefix="ammr-fmu-build-") as tmp:
        lib = Path(tmp) / f"{MODEL_IDENTIFIER}.so"
        cmd = [*cc, *_CFLAGS, "-I", str(src), "-I", str(inc),
               *(str(src / c) for c in _C_SOURCES), "-o", str(lib), "-lm"]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        except (OSError, subprocess.TimeoutExpired) as e:
            raise FmuError(f"cannot run the C compiler ({shlex.join(cmd)}): {e}",
                           field="CC", value=cc[0]) from e
        if proc.returncode != 0 or not lib.is_file():
            raise FmuError(
                f"compiling the wheel-drive FMU failed (exit {proc.returncode}):\n"
                f"$ {shlex.join(cmd)}\n{proc.stdout}{proc.stderr}".rstrip(),
                field="CC", value=cc[0],
            )
        fd, part = tempfile.mkstemp(prefix=f".{MODEL_IDENTIFIER}-", suffix=".part", dir=out)
        try:
            with os.fdopen(fd, "wb") as fh, zipfile.ZipFile(fh, "w", zipfile.ZIP_DEFLATED) as zf:
                zf.write(src / "modelDescription.xml", "modelDescription.xml")
                zf.write(lib, f"binaries/{fmpy.platform}/{MODEL_IDENTIFIER}.so")
                for c in _C_SOURCES:
                    zf.write(src / c, f"sources/{c}")
            os.replace(part, target)
        except BaseException:
            Path(part).unlink(missing_ok=True)
            raise
    return target


# --------------------------------------------------------------------------------------------
# Using an FMU as the wheel drives


def _read_description(path: Path) -> tuple[Any, set[str]]:
    """Open ``path`` as an FMU and return fmpy's ModelDescription, or raise naming the problem."""
    from fmpy import read_model_description

    if not path.exists():
        raise FmuError(f"wheel FMU not found: {path}", field="wheel_fmu", value=str(path))
    if not path.is_file():
        raise FmuError(f"wheel FMU {path} is not a file", field="wheel_fmu", value=str(path))
    if not zipfile.is_zipfile(path):
        raise FmuError(f"{path} is not an FMU: not a ZIP archive", field="wheel_fmu", value=str(path))
    with zipfile.ZipFile(path) as zf:
        names = set(zf.namelist())
    if "modelDescription.xml" not in names:
        raise FmuError(f"{path} is not an FMU: it has no modelDescription.xml at its root",
                       field="wheel_fmu", value=str(path))
    # The version first: fmpy would validate against the schema of the version it finds and
    # report a schema problem where the real one is the FMI version.
    try:
        with zipfile.ZipFile(path) as zf, zf.open("modelDescription.xml") as fh:
            version = ElementTree.parse(fh).getroot().get("fmiVersion")
    except ElementTree.ParseError as e:
        raise FmuError(f"{path}: modelDescription.xml is not well-formed XML: {e}",
                       field="wheel_fmu", value=str(path)) from e
    if version != "2.0":
        raise FmuError(f"{path} is an FMI {version} FMU; the wheel drive needs FMI 2.0",
                       field="fmiVersion", value=version)
    try:
        return read_model_description(str(path), validate=True), names
    except Exception as e:  # fmpy raises bare Exception / ValidationError / lxml errors
        raise FmuError(f"{path}: invalid modelDescription.xml: {e}",
                       field="wheel_fmu", value=str(path)) from e


def _check_description(path: Path, md: Any, names: set[str], n: int) -> dict[str, Any]:
    """Check the FMI kind and the variable contract; return the variables by name."""
    import fmpy

    cs = md.coSimulation
    if cs is None:
        raise FmuError(
            f"{path} supports only Model Exchange; the wheel FMU must support Co-Simulation "
            f"(it is stepped on the runner's clock with fmi2DoStep)",
            field="fmuType", value="ModelExchange",
        )
    if n > 1 and cs.canBeInstantiatedOnlyOncePerProcess:
        raise FmuError(
            f"{path} can be instantiated only once per process; the plant needs {n} "
            f"instances (one per wheel)", field="canBeInstantiatedOnlyOncePerProcess", value=True,
        )

    by_name = {v.name: v for v in md.modelVariables}
    missing: list[str] = []
    wrong: list[str] = []
    for name, causality in [*((i, "input") for i in INPUTS), *((o, "output") for o in OUTPUTS)]:
        v = by_name.get(name)
        if v is None:
            missing.append(f"{name} (Real {causality})")
        elif v.type != "Real" or v.causality != causality:
            wrong.append(f"{name} is {v.type} {v.causality}, must be Real {causality}")
    if missing or wrong:
        parts = []
        if missing:
            parts.append("missing variables: " + ", ".join(missing))
        if wrong:
            parts.append("wrong variables: " + "; ".join(wrong))
        raise FmuError(
            f"{path} does not fit the wheel-drive contract: " + "; ".join(parts),
            field="variables", value=[m.split(" ", 1)[0] for m in missing] + [w.split(" ", 1)[0] for w in wrong],
        )

    binary = f"binaries/{fmpy.platform}/{cs.modelIdentifier}{fmpy.sharedLibraryExtension}"
    if binary not in names:
        have = sorted({p.split("/")[1] for p in names if p.startswith("binaries/") and p.count("/") >= 2})
        raise FmuError(
            f"{path} has no binary for this platform ({binary}); it has: "
            f"{', '.join(have) or 'no binaries'}", field="binaries", value=have,
        )
    return by_name


class FmuDrive:
    """``n`` wheel drives, each an instance of one Co-Simulation FMU (the DriveModel protocol).

    ``drive`` and ``encoder`` (robot.toml [base.drive], [base.encoder]) set the FMU's
    parameters ``time_constant_s``, ``max_accel_rad_s2``, ``inertia_kg_m2`` and ``nm_per_a``
    (= Kt * gear ratio) where the FMU has them; :attr:`parameters_set` lists those that were
    set. Each :meth:`step` is one ``fmi2DoStep(t, dt_s)`` per wheel with the inputs held over
    the step, ``t`` the sum of the previous steps since the last :meth:`reset`.

    Raises :class:`~ammr.errors.FmuError` for a missing or unsuitable FMU (naming every missing
    variable at once) and when the FMU reports an error at run time. Call :meth:`close` when
    done (or use ``with``).
    """

    def __init__(self, path: str | os.PathLike[str], drive: DriveSpec, encoder: EncoderSpec,
                 n: int = 4) -> None:
        if not isinstance(n, int) or isinstance(n, bool) or n < 1:
            raise InputError(f"number of wheel drives must be a positive integer, not {n!r}",
                             field="n", value=n)
        self.path = Path(path)
        self.n = n
        self._slaves: list[Any] = []
        self._unzip_dir: str | None = None
        self._closed = False
        self._fmu_messages: dict[str, str] = {}  # instance name -> its last warning or error

        md, names = _read_description(self.path)
        by_name = _check_description(self.path, md, names, n)
        self.model_description = md

        values = {
            "time_constant_s": drive.time_constant_s,
            "max_accel_rad_s2": drive.max_accel_rad_s2,
            "inertia_kg_m2": drive.inertia_kg_m2,
            "nm_per_a": drive.torque_constant_nm_a * encoder.gear_ratio,
        }
        settable = [p for p in PARAMETERS
                    if p in by_name and by_name[p].causality == "parameter"
                    and by_name[p].type == "Real" and by_name[p].variability in ("fixed", "tunable")]
        self.parameters_set: tuple[str, ...] = tuple(settable)
        """The parameters taken from the robot file; the FMU keeps its own values for the rest."""
        self._param_vr = [by_name[p].valueReference for p in settable]
        self._param_val = [values[p] for p in settable]

        uint2, real2 = ctypes.c_uint * 2, ctypes.c_double * 2
        self._vr_in = uint2(*(by_name[i].valueReference for i in INPUTS))
        self._vr_out = uint2(*(by_name[o].valueReference for o in OUTPUTS))
        self._in = real2()
        self._out = real2()
        self._w = [0.0] * n
        self._i = [0.0] * n
        self._t = 0.0

        try:
            self._instantiate(md)
            self._initialize()
        except BaseException:
            self.close()
            raise

    # -- setup ---------------------------------------------------------------------------------

    def _instantiate(self, md: Any) -> None:
        from fmpy import extract
        from fmpy.fmi2 import FMU2Slave

        self._unzip_dir = tempfile.mkdtemp(prefix="ammr-fmu-")
        try:
            extract(str(self.path), self._unzip_dir)
        except Exception as e:
            raise FmuError(f"cannot extract {self.path}: {e}", field="wheel_fmu",
                           value=str(self.path)) from e
        ident = md.coSimulation.modelIdentifier
        self._callbacks = self._make_callbacks()
        for k in range(self.n):
            try:
                slave = FMU2Slave(guid=md.guid, unzipDirectory=self._unzip_dir,
                                  modelIdentifier=ident, instanceName=f"wheel{k}")
            except Exception as e:  # missing symbols, unloadable library
                raise FmuError(f"cannot load {self.path} ({ident}): {e}", field="wheel_fmu",
                               value=str(self.path)) from e
            try:
                slave.instantiate(callbacks=self._callbacks)
            except Exception as e:
                slave.freeLibrary()
                raise FmuError(f"{self.path}: fmi2Instantiate failed for wheel {k}{self._fmu_says(k)}",
                               field="wheel_fmu", value=str(self.path)) from e
            self._slaves.append(slave)
        # The raw entry points (ctypes, argtypes set by fmpy), shared by all instances of the
        # one library: step() calls them directly with preallocated arrays and checks the status
        # itself, about half the time of fmpy's setReal/doStep/getReal (which build new ctypes
        # arrays and go through fmpy's _call wrapper on every call).
        dll = self._slaves[0].dll
        self._set_real = dll.fmi2SetReal
        self._get_real = dll.fmi2GetReal
        self._do_step = dll.fmi2DoStep
        self._components = [s.component for s in self._slaves]

    def _make_callbacks(self) -> Any:
        """fmpy's callbacks with our logger: FMU messages go to :mod:`logging` (not stdout, which
        the CLI's status line owns), and the last warning or error of each instance is kept for
        the FmuError that follows it."""
        from fmpy import calloc, free
        from fmpy.fmi2 import (fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                               fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)

        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(self._on_fmu_log)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        try:  # fmpy's native proxy formats the printf-style message (as fmpy itself does)
            from fmpy.logging import addLoggerProxy

            addLoggerProxy(ctypes.byref(cb))
        except Exception:  # no proxy for this platform: messages arrive unformatted
            pass
        return cb

    def _on_fmu_log(self, env: Any, instance: bytes | None, status: int, category: bytes | None,
                    message: bytes | None) -> None:
        try:
            name = (instance or b"?").decode("utf-8", "replace")
            text = (message or b"").decode("utf-8", "replace")
            level = _LOG_LEVELS[status] if 0 <= status < len(_LOG_LEVELS) else logging.ERROR
            _log.log(level, "%s %s [%s]: %s", self.path.name, name,
                     (category or b"").decode("utf-8", "replace"), text)
            if status >= 1:
                self._fmu_messages[name] = text
        except Exception:  # never let an exception unwind into the FMU's C code
            pass

    def _fmu_says(self, k: int) -> str:
        msg = self._fmu_messages.pop(f"wheel{k}", None)
        return f"; the FMU says: {msg}" if msg else ""

    def _initialize(self) -> None:
        """setupExperiment(0) → parameters → enter/exit initialization → read initial outputs."""
        self._t = 0.0
        for k, s in enumerate(self._slaves):
            try:
                s.setupExperiment(startTime=0.0)
                if self._param_vr:
                    s.setReal(self._param_vr, self._param_val)
                s.enterInitializationMode()
                s.exitInitializationMode()
                w, cur = s.getReal(list(self._vr_out))
            except Exception as e:
                raise FmuError(f"{self.path}: initialising wheel {k} failed: {str(e).rstrip('.')}{self._fmu_says(k)}",
                               field="wheel_fmu", value=str(self.path)) from e
            self._w[k], self._i[k] = w, cur

    # -- DriveModel ------------------------------------------------------------------------------

    def reset(self) -> None:
        """Back to rest at t = 0 (fmi2Reset, then the same initialisation as at construction)."""
        self._check_open()
        for k, s in enumerate(self._slaves):
            try:
                s.reset()
            except Exception as e:
                raise FmuError(f"{self.path}: fmi2Reset failed for wheel {k}: {e}{self._fmu_says(k)}",
                               field="wheel_fmu", value=str(self.path)) from e
        self._initialize()

    def step(self, dt_s: float, target_rad_s: Sequence[float], load_nm: Sequence[float]) -> None:
        """Advance every wheel by ``dt_s`` with its target speed and load held over the step."""
        if self._closed:  # the components are freed: calling into them would crash
            self._check_open()
        set_real, get_real, do_step = self._set_real, self._get_real, self._do_step
        vr_in, vr_out, inp, out = self._vr_in, self._vr_out, self._in, self._out
        w, cur, t = self._w, self._i, self._t
        for k, c in enumerate(self._components):
            inp[0] = target_rad_s[k]
            inp[1] = load_nm[k]
            if (set_real(c, vr_in, 2, inp) > _FMI_OK_OR_WARNING
                    or do_step(c, t, dt_s, 1) > _FMI_OK_OR_WARNING
                    or get_real(c, vr_out, 2, out) > _FMI_OK_OR_WARNING):
                raise FmuError(
                    f"{self.path}: wheel {k} failed at t = {t:.6f} s (dt = {dt_s} s, target "
                    f"{target_rad_s[k]} rad/s, load {load_nm[k]} N*m){self._fmu_says(k)}",
                    field="wheel_fmu", value=str(self.path),
                )
            w[k] = out[0]
            cur[k] = out[1]
        self._t = t + dt_s

    @property
    def speed_rad_s(self) -> list[float]:
        """Wheel speeds [rad/s] after the last step (the same list object, updated in place)."""
        return self._w

    @property
    def current_a(self) -> list[float]:
        """Motor currents [A] after the last step (the same list object, updated in place)."""
        return self._i

    @property
    def time_s(self) -> float:
        """The FMU time: the sum of the steps since construction or the last reset."""
        return self._t

    # -- lifecycle -------------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise FmuError(f"the FMU drive for {self.path} is closed", field="wheel_fmu",
                           value=str(self.path))

    def close(self) -> None:
        """Terminate and free every instance and delete the extracted FMU. Idempotent."""
        if self._closed:
            return
        self._closed = True
        slaves, self._slaves, self._components = self._slaves, [], []
        for s in slaves:
            try:
                s.terminate()
            except Exception:
                pass  # an instance that failed to initialise may refuse; free it anyway
            try:
                s.freeInstance()
            except Exception:
                pass
        if self._unzip_dir is not None:
            shutil.rmtree(self._unzip_dir, ignore_errors=True)
            self._unzip_dir = None

    def __enter__(self) -> "FmuDrive":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
