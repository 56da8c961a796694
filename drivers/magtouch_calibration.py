"""The MagTouch fingertip's calibration file: a polynomial ridge model as plain data.

This module needs only numpy and the standard library (no squeezelab, no
scikit-learn), so it can be copied to the machine where the fingertip is
calibrated.

The model
=========

Inputs: the 12 baseline-subtracted magnetic field values in microtesla, in the
fingertip PCB's taxel order, taxel-major::

    x = [X0, Y0, Z0, X1, Y1, Z1, X2, Y2, Z2, X3, Y3, Z3]

Outputs: 12 forces in newton, in the same order
(``Fx0, Fy0, Fz0, Fx1, ...``).  The prediction is::

    z      = (x - input_offset) / input_scale                 # (12,)
    phi[j] = prod_i z[i] ** exponents[j, i]                   # (F,) polynomial features
    force  = coef @ phi + intercept                           # (12,)

``exponents`` is an (F, 12) array of non-negative integers -- exactly
scikit-learn's ``PolynomialFeatures.powers_`` (a row of zeros is the bias
feature); ``coef`` (12, F) and ``intercept`` (12,) are ``Ridge.coef_`` and
``Ridge.intercept_``.  ``input_offset``/``input_scale`` default to 0 and 1
(use them for a ``StandardScaler`` in front).  :func:`from_sklearn` copies
these attributes from fitted objects without importing scikit-learn.

The file
========

``.npz`` (``numpy.savez``) or ``.json``, chosen by the file name's suffix, with
the keys ``format`` (``"magtouch-calibration"``), ``version`` (1),
``exponents``, ``coef``, ``intercept``, ``input_offset``, ``input_scale``.
An npz is read with ``allow_pickle=False``: a file that holds pickled
objects is refused, never unpickled.  The driver clamps the forces and
reorders the taxels *after* this model (see ``squeezelab.drivers.magtouch``).

Example::

    from squeezelab.drivers.magtouch_calibration import from_sklearn, save
    save("magtouch.npz", from_sklearn(poly, ridge))
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.lib.npyio import NpzFile

FORMAT = "magtouch-calibration"
VERSION = 1
N_IN = 12
N_OUT = 12
INPUT_NAMES = tuple(f"{a}{t}" for t in range(4) for a in "XYZ")
OUTPUT_NAMES = tuple(f"F{a}{t}" for t in range(4) for a in "xyz")


_PICKLE = "refused: it holds pickled Python objects; a calibration is plain arrays (write it with save())"


class CalibrationError(ValueError):
    """The calibration file is missing, unreadable or not a valid model (one line)."""


def _array(v: Any, name: str, shape: tuple[int | None, ...], dtype: type) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=dtype)
    except (TypeError, ValueError) as e:
        raise CalibrationError(f"{name}: not an array of numbers ({e})") from None
    if a.ndim != len(shape) or any(want is not None and got != want for got, want in zip(a.shape, shape)):
        want = "(" + ", ".join("F" if s is None else str(s) for s in shape) + ")"
        raise CalibrationError(f"{name}: shape {a.shape}, expected {want}")
    return a


@dataclass(frozen=True)
class MagTouchCalibration:
    """Polynomial features + ridge regression: 12 fields (uT) -> 12 forces (N)."""

    exponents: np.ndarray                # (F, 12) int
    coef: np.ndarray                     # (12, F)
    intercept: np.ndarray                # (12,)
    input_offset: np.ndarray = field(default_factory=lambda: np.zeros(N_IN))
    input_scale: np.ndarray = field(default_factory=lambda: np.ones(N_IN))

    def __post_init__(self) -> None:
        raw_exp = np.asarray(self.exponents)
        if raw_exp.size and not np.all(np.equal(np.mod(raw_exp, 1), 0)):
            raise CalibrationError("exponents: must be whole numbers")
        exp = _array(self.exponents, "exponents", (None, N_IN), np.int64)
        if exp.shape[0] == 0 or (exp < 0).any() or (exp > 10).any():
            raise CalibrationError("exponents: need at least one feature, each exponent in 0..10")
        f = exp.shape[0]
        coef = _array(self.coef, "coef", (N_OUT, f), np.float64)
        inter = _array(self.intercept, "intercept", (N_OUT,), np.float64)
        off = _array(self.input_offset, "input_offset", (N_IN,), np.float64)
        scale = _array(self.input_scale, "input_scale", (N_IN,), np.float64)
        for name, a in (("coef", coef), ("intercept", inter), ("input_offset", off), ("input_scale", scale)):
            if not np.isfinite(a).all():
                raise CalibrationError(f"{name}: holds NaN or infinite values")
        if (scale == 0).any():
            raise CalibrationError("input_scale: must not be 0")
        for name, a in (("exponents", exp), ("coef", coef), ("intercept", inter), ("input_offset", off),
                        ("input_scale", scale)):
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    @property
    def n_features(self) -> int:
        return int(self.exponents.shape[0])

    def features(self, x: np.ndarray) -> np.ndarray:
        """Polynomial features of one input (12,) -> (F,), or of many (N, 12) -> (N, F)."""
        z = (np.asarray(x, dtype=np.float64) - self.input_offset) / self.input_scale
        return np.prod(z[..., None, :] ** self.exponents, axis=-1)

    def predict(self, x: np.ndarray) -> np.ndarray:
        """Forces (N) for fields (uT): (12,) -> (12,) or (N, 12) -> (N, 12)."""
        return self.features(x) @ self.coef.T + self.intercept

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT, "version": VERSION,
            "inputs": list(INPUT_NAMES), "outputs": list(OUTPUT_NAMES),
            "exponents": self.exponents.tolist(), "coef": self.coef.tolist(),
            "intercept": self.intercept.tolist(), "input_offset": self.input_offset.tolist(),
            "input_scale": self.input_scale.tolist(),
        }


def linear(gain_n_per_ut: Any, intercept: Any = None) -> MagTouchCalibration:
    """A first-order model ``force[i] = gain[i] * x[i] + intercept[i]`` (for bring-up and tests)."""
    gain = np.broadcast_to(np.asarray(gain_n_per_ut, dtype=np.float64), (N_OUT,))
    return MagTouchCalibration(
        exponents=np.eye(N_IN, dtype=np.int64), coef=np.diag(gain),
        intercept=np.zeros(N_OUT) if intercept is None else intercept,
    )


def from_sklearn(poly: Any, ridge: Any, input_offset: Any = None, input_scale: Any = None) -> MagTouchCalibration:
    """From a fitted ``PolynomialFeatures`` and ``Ridge`` (reads ``powers_``, ``coef_``, ``intercept_`` only)."""
    return MagTouchCalibration(
        exponents=np.asarray(poly.powers_), coef=np.atleast_2d(ridge.coef_),
        intercept=np.broadcast_to(np.asarray(ridge.intercept_, dtype=np.float64), (N_OUT,)),
        input_offset=np.zeros(N_IN) if input_offset is None else input_offset,
        input_scale=np.ones(N_IN) if input_scale is None else input_scale,
    )


def save(path: str | Path, cal: MagTouchCalibration) -> Path:
    """Write ``cal`` as ``.npz`` or ``.json`` (by suffix), whole or not at all: written beside
    ``path`` under a temporary name and renamed over it (a full disk never leaves a cut file)."""
    path = Path(path)
    d = cal.to_dict()
    if path.suffix not in (".json", ".npz"):
        raise CalibrationError(f"{path}: use a .npz or .json file name")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with tmp.open("wb") as f:
            if path.suffix == ".json":
                f.write((json.dumps(d, indent=1) + "\n").encode("utf-8"))
            else:
                np.savez(f, format=np.array(FORMAT), version=np.array(VERSION), exponents=cal.exponents,
                         coef=cal.coef, intercept=cal.intercept, input_offset=cal.input_offset,
                         input_scale=cal.input_scale)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def _from_mapping(d: Any, source: str) -> MagTouchCalibration:
    if not hasattr(d, "keys"):
        raise CalibrationError(f"{source}: not a calibration (expected an object with named arrays)")
    fmt = d["format"] if "format" in d.keys() else None
    fmt = str(np.asarray(fmt)) if fmt is not None else None
    if fmt != FORMAT:
        raise CalibrationError(f"{source}: 'format' is {fmt!r}, expected {FORMAT!r}")
    version = int(np.asarray(d["version"])) if "version" in d.keys() else None
    if version != VERSION:
        raise CalibrationError(f"{source}: version {version!r} is not supported (this reader: {VERSION})")
    missing = [k for k in ("exponents", "coef", "intercept") if k not in d.keys()]
    if missing:
        raise CalibrationError(f"{source}: missing {', '.join(missing)}")
    try:
        return MagTouchCalibration(
            exponents=d["exponents"], coef=d["coef"], intercept=d["intercept"],
            input_offset=d["input_offset"] if "input_offset" in d.keys() else np.zeros(N_IN),
            input_scale=d["input_scale"] if "input_scale" in d.keys() else np.ones(N_IN),
        )
    except CalibrationError as e:
        raise CalibrationError(f"{source}: {e}") from None


def load(path: str | Path) -> MagTouchCalibration:
    """Read a calibration file; :class:`CalibrationError` (one line) for anything wrong with it."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: no such calibration file")
    if path.suffix == ".json":
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise CalibrationError(f"{path}: not a JSON calibration ({e})") from None
        return _from_mapping(d, str(path))
    if path.suffix == ".npz":
        try:
            archive = np.load(path, allow_pickle=False)
        except ValueError:               # a pickle, refused by allow_pickle=False
            raise CalibrationError(f"{path}: {_PICKLE}") from None
        except (OSError, EOFError, zipfile.BadZipFile) as e:
            raise CalibrationError(f"{path}: not an npz calibration ({e})") from None
        if not isinstance(archive, NpzFile):
            raise CalibrationError(f"{path}: not an npz archive (one array, not named arrays)")
        try:
            d = {k: archive[k] for k in archive.files}
        except ValueError:               # object arrays inside the archive
            raise CalibrationError(f"{path}: {_PICKLE}") from None
        except (OSError, EOFError, zipfile.BadZipFile) as e:
            raise CalibrationError(f"{path}: not an npz calibration ({e})") from None
        finally:
            archive.close()
        return _from_mapping(d, str(path))
    raise CalibrationError(f"{path}: unknown calibration format (use .npz or .json)")
