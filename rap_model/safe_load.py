"""`torch.load` that never runs a pickle: weights_only=True plus an explicit allow-list.

RAP's own trainer (PyTorch Lightning) writes checkpoints that hold, besides tensors, numpy's RNG
state (`np.random.get_state()`, stored by RAP's `get_rng_state()`: an ndarray and numpy scalars),
scheduler states (`collections.Counter`, allowed by torch already), and the Lightning bookkeeping
(plain dicts; hyper-parameters may be an `AttributeDict`, read back as a dict; paths a `pathlib` path). RAP reads them
with `weights_only=False`, i.e. runs whatever the pickle says. Here only the globals below may be
named by a pickle; each one only builds data (an array, a scalar, a dict, a path), never calls out.
Anything else is refused with one line naming the global; nothing of the file is executed.

    payload = safe_torch_load(path)    # CheckpointError (a ValueError) on refusal or a foreign file
"""

from __future__ import annotations

import os
import pathlib
import pickle
import re

import numpy as np
import torch



def _numpy_globals() -> list:
    """numpy's array and scalar reconstructors under the names numpy 1.x and 2.x pickle them with."""
    core = getattr(np, "_core", None) or np.core
    reconstruct, scalar = core.multiarray._reconstruct, core.multiarray.scalar
    allowed = [np.ndarray, np.dtype,
               (reconstruct, "numpy.core.multiarray._reconstruct"), (reconstruct, "numpy._core.multiarray._reconstruct"),
               (scalar, "numpy.core.multiarray.scalar"), (scalar, "numpy._core.multiarray.scalar")]
    # numpy >= 1.25 may name the dtype classes (numpy.dtypes.Float32DType, ...) when pickling a dtype.
    for kind in (np.bool_, np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16, np.uint32, np.uint64,
                 np.float16, np.float32, np.float64, np.complex64, np.complex128):
        cls = type(np.dtype(kind))
        if cls is not np.dtype:
            allowed.append((cls, f"numpy.dtypes.{cls.__name__}"))
    return allowed


def allowed_globals() -> list:
    """The allow-list handed to `torch.serialization.safe_globals` (objects or (object, pickled name))."""
    return [*_numpy_globals(),
            # Lightning's hyper-parameter dict (a dict with attribute access) is read back as a plain dict.
            (dict, "lightning.fabric.utilities.data.AttributeDict"),
            (dict, "pytorch_lightning.utilities.parsing.AttributeDict"),
            pathlib.PosixPath, pathlib.WindowsPath, pathlib.PurePosixPath, pathlib.PureWindowsPath]


_GLOBAL_IN_MESSAGE = re.compile(r"(?:Unsupported global: GLOBAL|GLOBAL) ([\w.]+)")


def safe_torch_load(path: str | os.PathLike, error: type[ValueError] = ValueError):
    """`torch.load(path)` on CPU with weights_only=True and `allowed_globals()`; raises `error`
    (one line) for a refused global (named; nothing executed) or an unreadable file."""
    try:
        with torch.serialization.safe_globals(allowed_globals()):
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as failure:
        text = " ".join(str(failure).split())
        found = _GLOBAL_IN_MESSAGE.search(text)
        if found:
            raise error(f"{path}: refused to load: its pickle names {found.group(1)!r}, which is not on the "
                        f"allow-list of data types (rap_model.safe_load); nothing of it was executed") from None
        raise error(f"{path}: refused to load: {text[:200]}") from None
    except Exception as failure:  # torch.load raises many types (zip, runtime, EOF) for foreign files
        raise error(f"{path}: not a checkpoint (torch.load failed: {type(failure).__name__}: "
                    f"{' '.join(str(failure).split())[:160]})") from None
