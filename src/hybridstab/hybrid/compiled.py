"""Fast evaluation of CasADi functions: generated C, compiled once, cached on disk.

Calling a ``casadi.Function`` from Python costs ~100 µs of overhead per call, which
dominates ODE integration. Here a set of functions is turned into C with CasADi's code
generator, compiled into a shared library with the system C compiler and called through
ctypes with preallocated work arrays (~15 µs per call for the compass gait's
vector field, against ~110 µs through CasADi).

The library is cached under ``$HYBRIDSTAB_CACHE_DIR`` (default ``~/.cache/hybridstab``),
keyed by the SHA-256 of the generated source and the compiler command, so a second run
with the same model starts without compiling. Writes are atomic (temp file + rename), so
concurrent runs never see a half-written library. Without a working C compiler (or with
``HYBRIDSTAB_NO_COMPILE=1``) the functions fall back to CasADi's virtual machine, which is
slower but gives the same numbers.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

_CFLAGS = ("-shared", "-fPIC")
_LOADED: dict[str, ctypes.CDLL] = {}


def cache_dir() -> Path:
    root = os.environ.get("HYBRIDSTAB_CACHE_DIR")
    return Path(root) if root else Path.home() / ".cache" / "hybridstab"


class NativeFunction:
    """A compiled CasADi function with dense inputs and outputs, called through ctypes.

    Inputs and outputs live in buffers allocated once, whose addresses the C code is given
    at construction: a call copies the inputs in and the outputs out (taking an array's
    address from Python costs more than the copy). Not thread-safe.
    """

    def __init__(self, lib: ctypes.CDLL, fn: ca.Function) -> None:
        self.name = fn.name()
        self.library = str(lib._name)  # the shared library's path
        self._fn = getattr(lib, self.name)
        self._fn.restype = ctypes.c_int
        sizes = [ctypes.c_longlong() for _ in range(4)]
        getattr(lib, f"{self.name}_work")(*[ctypes.byref(v) for v in sizes])
        n_arg, n_res, n_iw, n_w = (max(int(v.value), 1) for v in sizes)
        self._in_shapes = [tuple(fn.size_in(i)) for i in range(fn.n_in())]
        self._out_shapes = [tuple(fn.size_out(i)) for i in range(fn.n_out())]
        # (cols, rows) in C order is (rows, cols) in column-major order, as CasADi wants.
        self._in = [np.zeros((c, r)) for r, c in self._in_shapes]
        self._out = [np.zeros((c, r)) for r, c in self._out_shapes]
        # Views a call writes through / copies out of: flat and (rows, cols) inputs, 1-D
        # column-vector outputs and (rows, cols) matrices.
        self._in_flat = [b.reshape(-1) for b in self._in]
        self._in_matrix = [b.T for b in self._in]
        self._out_views = [
            b[0] if c == 1 else b.T for b, (_, c) in zip(self._out, self._out_shapes, strict=True)
        ]
        self._arg = (ctypes.c_void_p * n_arg)(*[b.ctypes.data for b in self._in])
        self._res = (ctypes.c_void_p * n_res)(*[b.ctypes.data for b in self._out])
        self._iw = np.zeros(n_iw, dtype=np.int64)
        self._w = np.zeros(n_w)
        self._fn.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
        self._call = (
            ctypes.addressof(self._arg),
            ctypes.addressof(self._res),
            self._iw.ctypes.data,
            self._w.ctypes.data,
            0,
        )

    def size_in(self, i: int) -> tuple[int, ...]:
        """(rows, cols) of input i."""
        return self._in_shapes[i]

    def __call__(self, *inputs: np.ndarray) -> tuple[np.ndarray, ...]:
        """Evaluate; column-vector outputs come back 1-D, matrices as (rows, cols)."""
        if len(inputs) != len(self._in):
            raise ValueError(f"{self.name}: expected {len(self._in)} inputs, got {len(inputs)}")
        for i, value in enumerate(inputs):
            matrix = self._in_matrix[i]
            if getattr(value, "shape", None) == matrix.shape:
                matrix[...] = value
                continue
            flat = np.ravel(value)
            if flat.size != matrix.size:
                raise ValueError(
                    f"{self.name}: input {i} must have {matrix.size} elements, got {flat.size}"
                )
            self._in_flat[i][:] = flat
        if self._fn(*self._call) != 0:
            raise FloatingPointError(f"compiled function {self.name} reported an error")
        return tuple(v.copy() for v in self._out_views)


class VMFunction:
    """Same interface as :class:`NativeFunction`, evaluated by CasADi's virtual machine."""

    def __init__(self, fn: ca.Function) -> None:
        self.name = fn.name()
        self._fn = fn

    def size_in(self, i: int) -> tuple[int, ...]:
        """(rows, cols) of input i."""
        return tuple(self._fn.size_in(i))

    def __call__(self, *inputs: np.ndarray) -> tuple[np.ndarray, ...]:
        try:
            out = self._fn.call([np.asarray(v, dtype=float) for v in inputs])
        except RuntimeError as exc:  # e.g. a QR node's singular matrix, as C's error return
            raise FloatingPointError(f"{self.name}: evaluation failed ({exc})"[:300]) from None
        dense = [np.array(ca.DM(o).full()) for o in out]
        return tuple(d[:, 0] if d.shape[1] == 1 else d for d in dense)


def _densified(fn: ca.Function) -> ca.Function:
    """A copy of ``fn`` whose outputs are dense, so C writes plain column-major arrays: an
    SX copy, except for an MX function with nodes SX cannot hold (e.g. a linear solver's
    factorization, which stays one node in C instead of a symbolic elimination)."""
    if fn.is_a("MXFunction"):
        try:
            fn = fn.expand()
        except RuntimeError:
            mx = fn.mx_in()
            return ca.Function(fn.name(), mx, [ca.densify(o) for o in fn.call(mx)])
    args = fn.sx_in()
    return ca.Function(fn.name(), args, [ca.densify(o) for o in fn.call(args)])


#: Below this many SX instructions in all, a set of functions compiles as one library;
#: above it, as ``SPLIT_LIBRARIES`` libraries compiled side by side (a fixed number, so
#: that the sources, and the cache's keys, do not depend on the machine's cores).
SPLIT_INSTRUCTIONS = 20_000
SPLIT_LIBRARIES = 2


@dataclass
class _Build:
    """One library: its cached path, or the compiler still running on its source."""

    label: str
    target: Path
    proc: subprocess.Popen | None = None
    tmp: tempfile.TemporaryDirectory | None = None
    failure: str | None = None


def _start(source: str, label: str, optimize: str) -> _Build | None:
    """The library of ``source`` from the cache, or its compilation started (None without
    a compiler)."""
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None or os.environ.get("HYBRIDSTAB_NO_COMPILE") == "1":
        return None
    flags = (optimize, *_CFLAGS)
    key = hashlib.sha256("\0".join((source, cc, *flags)).encode()).hexdigest()[:24]
    build = _Build(label, cache_dir() / f"{label}-{key}.so")
    if build.target.exists():
        return build
    build.target.parent.mkdir(parents=True, exist_ok=True)
    build.tmp = tempfile.TemporaryDirectory(dir=build.target.parent)
    c_file = Path(build.tmp.name) / f"{label}.c"
    try:
        c_file.write_text(source)
        build.proc = subprocess.Popen(
            [cc, *flags, str(c_file), "-o", str(Path(build.tmp.name) / "lib.so"), "-lm"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
    except OSError as exc:
        build.failure = str(exc)
    return build


def _finish(build: _Build | None) -> Path | None:
    """Wait for a started compilation; its library's path, or None (with a warning) where
    it failed."""
    if build is None:
        return None
    if build.proc is not None and build.tmp is not None:
        _, err = build.proc.communicate()
        if build.proc.returncode != 0:
            build.failure = err.strip()[:300]
        else:
            os.replace(Path(build.tmp.name) / "lib.so", build.target)
    if build.tmp is not None:
        build.tmp.cleanup()
    if build.failure is not None:
        warnings.warn(
            f"C compilation of {build.label} failed ({build.failure}); "
            "falling back to CasADi's virtual machine",
            RuntimeWarning,
            stacklevel=3,
        )
        return None
    return build.target


def _size(fn: ca.Function) -> int:
    return fn.n_instructions() if fn.is_a("SXFunction") else 0


def _groups(dense: list[ca.Function]) -> list[list[ca.Function]]:
    """The functions in libraries to compile side by side: a composite with the functions
    it calls in one (so none is compiled twice), the rest spread by size (largest first,
    each to the lightest library); one library below ``SPLIT_INSTRUCTIONS``."""
    index = {fn.name(): i for i, fn in enumerate(dense)}
    unit = list(range(len(dense)))  # union–find over the functions' indices

    def root(i: int) -> int:
        while unit[i] != i:
            i = unit[i]
        return i

    for i, fn in enumerate(dense):
        if not fn.is_a("SXFunction"):
            for callee in fn.find_functions():
                if callee.name() in index:
                    unit[root(index[callee.name()])] = root(i)
    members: dict[int, list[int]] = {}
    for i in range(len(dense)):
        members.setdefault(root(i), []).append(i)
    units = sorted(members.values(), key=lambda u: -sum(_size(dense[i]) for i in u))
    total = sum(_size(fn) for fn in dense)
    count = 1 if total < SPLIT_INSTRUCTIONS else min(len(units), SPLIT_LIBRARIES)
    loads = [0] * count
    groups: list[list[int]] = [[] for _ in range(count)]
    for u in units:
        g = loads.index(min(loads))
        groups[g] += u
        loads[g] += sum(_size(dense[i]) for i in u)
    return [[dense[i] for i in sorted(g)] for g in groups if g]


def compile_functions(
    functions: Sequence[ca.Function],
    label: str,
    optimize: str = "-O1",
    composites: Sequence[Callable[[dict[str, ca.Function]], ca.Function]] = (),
) -> dict[str, NativeFunction | VMFunction]:
    """Compile ``functions`` (unique names) into cached libraries (one, or for large sets
    two compiled side by side, see :func:`_groups`); return callables by name.
    ``optimize``: the compiler's optimization flag (-O1 by default: the models' large
    expressions compile in seconds; a library called in a tight loop may pay for -O2).

    ``composites``: builders of MX functions with dense outputs that call the others (given
    the compiled copies by name), e.g. one function for what a right-hand side would
    otherwise ask of five: the generated code calls the shared copies, so composing adds no
    second copy of them (they are not expanded to SX, which would inline them).

    Each callable takes NumPy arrays shaped like the function's inputs and returns a tuple
    of dense NumPy arrays: 1-D for column-vector outputs, (rows, cols) for matrices.
    """
    dense = [_densified(fn) for fn in functions]
    by_name = {fn.name(): fn for fn in dense}
    dense += [build(by_name) for build in composites]
    names = [fn.name() for fn in dense]
    if len(set(names)) != len(names):
        raise ValueError(f"compile_functions: function names must be unique, got {names}")
    groups = _groups(dense)
    builds = []
    for k, group in enumerate(groups):
        gen = ca.CodeGenerator(f"{label}.c", {"with_header": False})
        for fn in group:
            gen.add(fn)
        builds.append(_start(gen.dump(), label if len(groups) == 1 else f"{label}.{k}", optimize))
    out: dict[str, NativeFunction | VMFunction] = {}
    for group, build in zip(groups, builds, strict=True):
        path = _finish(build)
        if path is None:
            out |= {fn.name(): VMFunction(fn) for fn in group}
            continue
        lib = _LOADED.get(str(path))
        if lib is None:
            lib = _LOADED[str(path)] = ctypes.CDLL(str(path))
        out |= {fn.name(): NativeFunction(lib, fn) for fn in group}
    return {fn.name(): out[fn.name()] for fn in dense}
