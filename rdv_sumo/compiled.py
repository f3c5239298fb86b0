"""CasADi functions compiled to C once and kept in the user cache (`cache_dir("compiled")`).

The planner (`rdv_sumo.core.planner`) is handed a `CachedCompiler`; the core itself never
compiles or touches a file.  The C source comes from CasADi's code generator, the shared
library is keyed by a hash of that source, the compiler and its flags, and is published
atomically, so concurrent workers share it and a second build of the same problem costs only
the code generation (milliseconds).  The flags keep IEEE arithmetic as CasADi's own virtual
machine does it (no fast-math, no fused multiply-add), so compiled and interpreted solves give
the same numbers; with no C compiler (or `RDV_SUMO_NO_COMPILE=1`) nothing is compiled and the
planner runs interpreted, only slower.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import re
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca

from rdv_sumo.shipped import cache_dir

# -O2 without -march: x86-64's baseline has no FMA, and contraction is switched off anyway.
# The generated code keeps one static work memory per live caller, one by default: every
# planner alive at the same time in a process (a benchmark keeps several) needs its own.
MAX_CALLERS = 1024
FLAGS = (
    "-O2",
    "-fPIC",
    "-shared",
    "-ffp-contract=off",
    "-fno-fast-math",
    f"-DCASADI_MAX_NUM_THREADS={MAX_CALLERS}",
)
COMPILE_TIMEOUT_S = 600.0

# What the compiled sqpmethod writes into its (otherwise unused) lam_p output:
# lam_p[0] = status code, lam_p[1] = iterations.  The codes are `rdv_sumo.core.planner`'s.
_STATUS_DECL = "casadi_int iter_count=0, ls_iter=0;"
_CONVERGED = re.compile(
    r"if \((iter_count >= \d+ && pr_inf < [^;{}]*? && du_inf < [^;{}]*?)\) break;"
)
_MAX_ITER = re.compile(r"if \((iter_count >= \d+)\) break;")
_SMALL_STEP = re.compile(r"if \((iter_count >= 1 && [^;{}]*?dx_norminf <= [^;{}]*?)\) break;")
_LAM_P_OUT = re.compile(r"if \(d_nlp\.lam_p\) casadi_copy\(d_nlp\.lam_p, \d+, d_nlp\.lam_p\);")


def compile_disabled() -> bool:
    """True when `RDV_SUMO_NO_COMPILE` is set to anything but "" or "0"."""
    return os.environ.get("RDV_SUMO_NO_COMPILE", "") not in ("", "0")


def find_compiler() -> str | None:
    """The C compiler to use: `$CC` or gcc, when it is on the PATH."""
    return shutil.which(os.environ.get("CC") or "gcc")


def _patch_sqp_status(source: str) -> str:
    """The sqpmethod source with its exit reason and iteration count written to lam_p."""

    def one(pattern: re.Pattern[str], text: str, repl: str) -> str:
        out, n = pattern.subn(repl, text)
        if n != 1:
            raise ValueError(f"generated sqpmethod code has {n} matches of {pattern.pattern!r}")
        return out

    if source.count(_STATUS_DECL) != 1:
        raise ValueError("generated sqpmethod code: no unique iteration counter")
    source = source.replace(_STATUS_DECL, _STATUS_DECL + "\n  casadi_int rdv_status=0;")
    source = one(_CONVERGED, source, r"if (\1) { rdv_status=1; break; }")
    source = one(_MAX_ITER, source, r"if (\1) { rdv_status=2; break; }")
    source = one(_SMALL_STEP, source, r"if (\1) { rdv_status=3; break; }")
    return one(
        _LAM_P_OUT,
        source,
        r"\g<0>\n  if (d_nlp.lam_p) { d_nlp.lam_p[0] = rdv_status; d_nlp.lam_p[1] = iter_count; }",
    )


@dataclass
class CachedCompiler:
    """Compiles CasADi functions with a C compiler into `directory` (default: the user cache).

    `compile_s` adds up the time spent compiling (s), `loaded` counts libraries taken from the
    cache without compiling."""

    directory: Path | None = None
    compiler: str | None = field(default_factory=find_compiler)
    compile_s: float = 0.0
    compiled: int = 0
    loaded: int = 0

    @property
    def available(self) -> bool:
        return self.compiler is not None and not compile_disabled()

    def function(self, fn: ca.Function) -> ca.Function | None:
        """`fn` compiled: the same inputs and outputs, the same numbers; None if it cannot be."""
        return self._build(fn, sqp_status=False)

    def sqp_solver(self, solver: ca.Function) -> ca.Function | None:
        """A sqpmethod solver compiled whole (QP solver included).  Its lam_p output carries
        [status code, iterations] instead of the parameters' multipliers; None if it cannot be."""
        return self._build(solver, sqp_status=True)

    def _build(self, fn: ca.Function, sqp_status: bool) -> ca.Function | None:
        if not self.available:
            return None
        try:
            name = fn.name()
            gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
            gen.add(fn)
            source = gen.dump()
            if sqp_status:
                source = _patch_sqp_status(source)
            return self._load(name, source)
        except (RuntimeError, ValueError, OSError, subprocess.SubprocessError):
            return None

    def _load(self, name: str, source: str) -> ca.Function:
        assert self.compiler is not None
        key = hashlib.sha256(
            "\0".join([source, os.path.basename(self.compiler), *FLAGS, ca.__version__]).encode()
        ).hexdigest()[:24]
        folder = self.directory or cache_dir("compiled")
        library = folder / f"{name}-{key}.so"
        if not library.is_file():
            folder.mkdir(parents=True, exist_ok=True)
            # One compiler per library: workers that need it at the same time wait for it.
            with open(folder / f".{library.name}.lock", "w") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)
                if not library.is_file():
                    self._compile(name, source, library)
                    return ca.external(name, str(library))
        self.loaded += 1
        return ca.external(name, str(library))

    def _compile(self, name: str, source: str, library: Path) -> None:
        assert self.compiler is not None
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory(dir=library.parent, prefix=".build-") as tmp:
            c_file = Path(tmp) / f"{name}.c"
            c_file.write_text(source)
            out = Path(tmp) / library.name
            subprocess.run(
                [self.compiler, *FLAGS, str(c_file), "-o", str(out), "-lm"],
                check=True,
                capture_output=True,
                timeout=COMPILE_TIMEOUT_S,
            )
            os.replace(out, library)  # atomic: a concurrent reader sees all of it or none
        self.compile_s += time.perf_counter() - t0
        self.compiled += 1


_DEFAULT: CachedCompiler | None = None


def default_compiler() -> CachedCompiler:
    """The process's compiler on the user cache (one, so its `compile_s` adds up)."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = CachedCompiler()
    return _DEFAULT
