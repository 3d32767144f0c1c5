"""Loading pickles and ``.npz`` files without letting them run code.

``pickle.load`` calls whatever global a file names (``os.system``, ``builtins.eval`` …), so a
downloaded dataset or model file could run code just by being read.  The readers here admit only
the globals that plain data needs:

* numpy arrays, dtypes and scalars (the names numpy 1.26 and 2.x write: ``_reconstruct``,
  ``ndarray``, ``dtype``, ``scalar``, and ``_frombuffer`` for protocol-5 pickles, under both
  ``numpy.core`` and ``numpy._core``);
* builtin containers and scalars (dict, list, tuple, set, frozenset, int, float, complex, str,
  bytes, bytearray, bool; None needs no global), ``collections.OrderedDict``, and
  ``_codecs.encode``, with which protocol-2 pickles written by Python 3 store bytes (it only
  converts strings to bytes);
* whatever a caller adds for one call with ``extra_allowed`` (the SMPL-X reader adds the
  scipy.sparse matrix classes of the official ``.pkl`` model files).

Any other global is refused before it is imported or called, with one line naming the file and
the global.  Truncated or corrupt files raise the same one-line error class.
"""

import builtins
import collections
import importlib
import pickle
import zipfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from xavatar.errors import DataError

#: builtins a data pickle may name (``__builtin__`` in Python 2 pickles).
_BUILTINS = frozenset(
    ("dict", "list", "tuple", "set", "frozenset", "int", "float", "complex", "str", "bytes",
     "bytearray", "bool")
)  # fmt: skip
#: numpy globals per submodule of ``numpy.core`` / ``numpy._core``.
_NUMPY_CORE = {"multiarray": ("_reconstruct", "scalar"), "numeric": ("_frombuffer",)}


class _Refused(Exception):
    """A pickle named a global outside the allow-list (carries the dotted name)."""


def _numpy_core(submodule: str):
    """The installed numpy's ``core.<submodule>`` (``numpy._core`` from numpy 2 on).

    numpy 1.x pickles name ``numpy.core`` and numpy 2.x ones ``numpy._core``; both are resolved
    to the installed module directly, avoiding numpy 2's deprecation shim for ``numpy.core``.
    """
    import numpy

    base = "numpy._core" if int(numpy.__version__.split(".")[0]) >= 2 else "numpy.core"
    return importlib.import_module(f"{base}.{submodule}")


def _allowed_global(module: str, name: str) -> Any:
    """The object for an admitted (module, name), or raise :class:`_Refused`."""
    if module in ("builtins", "__builtin__") and name in _BUILTINS:
        return getattr(builtins, name)
    if (module, name) == ("collections", "OrderedDict"):
        return collections.OrderedDict
    if (module, name) == ("_codecs", "encode"):
        import codecs

        return codecs.encode
    if (module, name) in (("numpy", "ndarray"), ("numpy", "dtype")):
        import numpy

        return getattr(numpy, name)
    for base in ("numpy.core.", "numpy._core."):
        sub = module.removeprefix(base)
        if module.startswith(base) and name in _NUMPY_CORE.get(sub, ()):
            return getattr(_numpy_core(sub), name)
    raise _Refused(f"{module}.{name}")


class SafeUnpickler(pickle.Unpickler):
    """An unpickler that resolves only allow-listed globals (see the module docstring).

    ``extra``: dotted name → object to return for it (admitted on top of the defaults).
    """

    def __init__(self, file, *, encoding: str = "latin1", extra: Mapping[str, Any] | None = None):
        super().__init__(file, encoding=encoding)
        self._extra = dict(extra or {})

    def find_class(self, module: str, name: str) -> Any:
        dotted = f"{module}.{name}"
        if dotted in self._extra:
            return self._extra[dotted]
        return _allowed_global(module, name)


def _resolve_extra(extra_allowed: Iterable[str] | Mapping[str, Any]) -> dict[str, Any]:
    """``extra_allowed`` as dotted name → object; plain names are imported when first used."""
    if isinstance(extra_allowed, Mapping):
        return dict(extra_allowed)
    resolved = {}
    for dotted in extra_allowed:
        module, _, name = dotted.rpartition(".")
        resolved[dotted] = getattr(importlib.import_module(module), name)
    return resolved


def _refusal(label: str, dotted: str) -> str:
    if dotted.split(".")[0] == "chumpy":
        return (
            f"{label} holds chumpy objects ({dotted!r}), which xavatar does not load; use the "
            ".npz version of the model files instead"
        )
    return (
        f"{label} names the global {dotted!r}, which a data file may not contain "
        "(refused for safety)"
    )


def _one_line(exc: BaseException) -> str:
    return " ".join(f"{type(exc).__name__}: {exc}".split())


def unpickle(
    file,
    label: str,
    *,
    encoding: str = "latin1",
    error: type[Exception] = DataError,
    extra_allowed: Iterable[str] | Mapping[str, Any] = (),
) -> Any:
    """Unpickle from an open binary ``file``; ``label`` names it in error messages."""
    try:
        return SafeUnpickler(file, encoding=encoding, extra=_resolve_extra(extra_allowed)).load()
    except _Refused as refused:
        raise error(_refusal(label, str(refused))) from None
    except Exception as exc:  # EOFError, UnpicklingError, bad reduce arguments …
        raise error(f"{label} is not a readable pickle ({_one_line(exc)})") from None


def load_pickle(
    path: str | Path,
    *,
    encoding: str = "latin1",
    error: type[Exception] = DataError,
    extra_allowed: Iterable[str] | Mapping[str, Any] = (),
) -> Any:
    """Read a pickle file that may hold only plain data (arrays, dicts, lists, numbers, str).

    ``encoding`` decodes Python 2 ``str`` objects (latin1 keeps numpy buffers intact);
    ``error``: the exception class raised, with one line, for missing, refused or unreadable
    files; ``extra_allowed``: dotted global names (or name → object) admitted for this call.
    """
    path = Path(path)
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise error(f"missing file {path}") from None
    except OSError as exc:
        raise error(f"cannot read {path} ({exc.strerror or exc})") from None
    with f:
        return unpickle(f, str(path), encoding=encoding, error=error, extra_allowed=extra_allowed)


def check_npz_pickles(
    path: str | Path,
    *,
    error: type[Exception] = DataError,
    extra_allowed: Iterable[str] | Mapping[str, Any] = (),
) -> list[str]:
    """Vet the object arrays of an ``.npz`` with the restricted unpickler; return their names.

    ``np.load(allow_pickle=False)`` already refuses object arrays; this is for files that a
    third-party loader will open with pickles allowed (the ``smplx`` package does): once
    every embedded pickle passed here, that load cannot run code.
    """
    import numpy as np

    path = Path(path)
    objects = []
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                with zf.open(info) as fp:
                    if _npy_dtype(fp, np).hasobject:
                        key = info.filename.removesuffix(".npy")
                        unpickle(fp, f"{path} ({key})", error=error, extra_allowed=extra_allowed)
                        objects.append(key)
    except error:
        raise
    except FileNotFoundError:
        raise error(f"missing file {path}") from None
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise error(f"{path} is not a readable .npz file ({_one_line(exc)})") from None
    return objects


def _npy_dtype(fp, np):
    """The dtype in the header of an open ``.npy`` stream, leaving ``fp`` at the data."""
    version = np.lib.format.read_magic(fp)
    if version == (1, 0):
        return np.lib.format.read_array_header_1_0(fp)[2]
    if version == (2, 0):
        return np.lib.format.read_array_header_2_0(fp)[2]
    raise ValueError(f"unsupported .npy format version {version}")
