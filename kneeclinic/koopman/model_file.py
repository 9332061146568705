"""Koopman model files: HDF5 datasets and attributes, never pickle.

Layout (format ``kneeclinic-koopman-model``, version 1)::

    /                     attrs: format, format_version, software_version, created_at,
                                 participant, preset, emg, delta, identity (SHA-256 of the
                                 numeric content), info_json (configuration, provenance =
                                 SHA-256 of every session file, validation metrics)
    /spec                 attrs: horizon, delta, emg, angle_history, duty_history
    /encoder              attrs: activation, n_layers
    /encoder/weight_<i>   float32 (out, in), as trained
    /encoder/bias_<i>     float32 (out,)
    /normalisation/transform, /normalisation/input_mean, /normalisation/input_std   float64
    /dynamics/A           float64 (d, d)
    /dynamics/B           float64 (d, m): columns duty, then EMG extensor, flexor
    /dynamics/C           float64 (d,) = [1 0 ... 0]

Loading checks the format name and version, every dataset's presence, dtype class and
shape against the others, and finiteness; any problem raises :class:`ModelFileError`
(a ValueError: the CLI prints its one line and exits 2) naming the file and the problem.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import h5py
import numpy as np

import kneeclinic
from kneeclinic.koopman.dataset import FeatureSpec
from kneeclinic.koopman.inference import KoopmanModel

FORMAT_NAME = "kneeclinic-koopman-model"
FORMAT_VERSION = 1


class ModelFileError(ValueError):
    """A model file is missing, not HDF5, truncated, of another format or version, or malformed."""

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


def model_identity(model: KoopmanModel) -> str:
    """SHA-256 over the numeric content (weights, normalisation, A, B, delay): names the model."""
    digest = hashlib.sha256()
    spec = model.spec
    digest.update(json.dumps([spec.horizon, spec.delta, spec.emg, spec.angle_history, spec.duty_history, model.activation]).encode())
    for w, b in model.layers:
        digest.update(np.ascontiguousarray(w).tobytes())
        digest.update(np.ascontiguousarray(b).tobytes())
    for array in (model.transform, model.input_mean, model.input_std, model.A, model.B):
        digest.update(np.ascontiguousarray(array, dtype=np.float64).tobytes())
    return digest.hexdigest()


def save_model(model: KoopmanModel, path: str | os.PathLike[str], *, overwrite: bool = False) -> str:
    """Write ``model`` to ``path``; returns its identity. Refuses an existing file unless ``overwrite``.

    The file is written to a temporary name beside the target and renamed into place,
    so a crash never leaves a half-written model under the real name.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise ModelFileError(path, "already exists (use --force to replace it)")
    if path.is_dir():
        raise ModelFileError(path, "is a folder")
    path.parent.mkdir(parents=True, exist_ok=True)
    identity = model_identity(model)
    info = dict(model.info)
    info["identity"] = identity
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with h5py.File(tmp, "w") as h5:
            attrs = h5.attrs
            attrs["format"] = FORMAT_NAME
            attrs["format_version"] = FORMAT_VERSION
            attrs["software_version"] = kneeclinic.__version__
            attrs["created_at"] = str(info.get("created_at", ""))
            attrs["participant"] = str(info.get("participant", ""))
            attrs["preset"] = str(info.get("preset", ""))
            attrs["emg"] = bool(model.emg)
            attrs["delta"] = int(model.delta)
            attrs["identity"] = identity
            attrs["info_json"] = json.dumps(info, allow_nan=True)
            spec = h5.create_group("spec")
            for key in ("horizon", "delta", "angle_history", "duty_history"):
                spec.attrs[key] = int(getattr(model.spec, key))
            spec.attrs["emg"] = bool(model.spec.emg)
            enc = h5.create_group("encoder")
            enc.attrs["activation"] = model.activation
            enc.attrs["n_layers"] = len(model.layers)
            for i, (w, b) in enumerate(model.layers):
                enc.create_dataset(f"weight_{i}", data=np.asarray(w, dtype=np.float32))
                enc.create_dataset(f"bias_{i}", data=np.asarray(b, dtype=np.float32))
            norm = h5.create_group("normalisation")
            norm.create_dataset("transform", data=np.asarray(model.transform, dtype=np.float64))
            norm.create_dataset("input_mean", data=np.asarray(model.input_mean, dtype=np.float64))
            norm.create_dataset("input_std", data=np.asarray(model.input_std, dtype=np.float64))
            dyn = h5.create_group("dynamics")
            dyn.create_dataset("A", data=np.asarray(model.A, dtype=np.float64))
            dyn.create_dataset("B", data=np.asarray(model.B, dtype=np.float64))
            dyn.create_dataset("C", data=model.C)
            dyn["B"].attrs["columns"] = json.dumps(["duty", "emg_extensor", "emg_flexor"][: model.n_inputs])
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return identity


def _array(h5: h5py.File, path: Path, name: str, kind: str = "f") -> np.ndarray:
    if name not in h5:
        raise ModelFileError(path, f"malformed model file: dataset '/{name}' is missing")
    obj = h5[name]
    if not isinstance(obj, h5py.Dataset):
        raise ModelFileError(path, f"malformed model file: '/{name}' is not a dataset")
    try:
        value = np.asarray(obj[()])
    except Exception as exc:
        raise ModelFileError(path, f"malformed model file: cannot read '/{name}': {exc}") from None
    if value.dtype.kind != kind:
        raise ModelFileError(path, f"malformed model file: '/{name}' has dtype {value.dtype}, expected floating point")
    if not np.all(np.isfinite(value)):
        raise ModelFileError(path, f"malformed model file: '/{name}' holds NaN or infinite values")
    return value


def _attr(obj: Any, path: Path, where: str, key: str) -> Any:
    if key not in obj.attrs:
        raise ModelFileError(path, f"malformed model file: attribute '{key}' of '{where}' is missing")
    value = obj.attrs[key]
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.generic):
        return value.item()
    return value


def _shape(path: Path, name: str, value: np.ndarray, expected: tuple[int, ...]) -> None:
    if value.shape != expected:
        raise ModelFileError(path, f"malformed model file: '/{name}' has shape {value.shape}, expected {expected}")


def load_model(path: str | os.PathLike[str]) -> KoopmanModel:
    """Read and check a model file; raises :class:`ModelFileError` naming the file and the problem."""
    path = Path(path)
    if not path.exists():
        raise ModelFileError(path, "no such model file")
    if path.is_dir():
        raise ModelFileError(path, "is a folder, not a model file")
    try:
        is_hdf5 = h5py.is_hdf5(path)
    except Exception:
        is_hdf5 = False
    if not is_hdf5:
        raise ModelFileError(path, "not an HDF5 file (empty, another format, or damaged at the start)")
    try:
        h5 = h5py.File(path, "r")
    except Exception as exc:
        raise ModelFileError(path, f"cannot open as HDF5 (truncated or damaged?): {exc}") from None
    try:
        with h5:
            return _read(h5, path)
    except ModelFileError:
        raise
    except Exception as exc:  # damage h5py reports while reading (truncation inside the file)
        raise ModelFileError(path, f"damaged model file: {exc}") from None


def _read(h5: h5py.File, path: Path) -> KoopmanModel:
    fmt = _attr(h5, path, "/", "format") if "format" in h5.attrs else None
    if fmt != FORMAT_NAME:
        raise ModelFileError(path, f"not a kneeclinic model file (format {fmt!r}, expected {FORMAT_NAME!r})")
    version = int(_attr(h5, path, "/", "format_version"))
    if version != FORMAT_VERSION:
        raise ModelFileError(path, f"model file format version {version} is not supported (this kneeclinic reads {FORMAT_VERSION})")
    for group in ("spec", "encoder", "normalisation", "dynamics"):
        if group not in h5 or not isinstance(h5[group], h5py.Group):
            raise ModelFileError(path, f"malformed model file: group '/{group}' is missing")
    g = h5["spec"]
    try:
        spec = FeatureSpec(
            horizon=int(_attr(g, path, "/spec", "horizon")),
            delta=int(_attr(g, path, "/spec", "delta")),
            emg=bool(_attr(g, path, "/spec", "emg")),
            angle_history=int(_attr(g, path, "/spec", "angle_history")),
            duty_history=int(_attr(g, path, "/spec", "duty_history")),
        )
    except (TypeError, ValueError) as exc:
        raise ModelFileError(path, f"malformed model file: /spec: {exc}") from None
    enc = h5["encoder"]
    activation = str(_attr(enc, path, "/encoder", "activation"))
    n_layers = int(_attr(enc, path, "/encoder", "n_layers"))
    if n_layers < 1:
        raise ModelFileError(path, f"malformed model file: /encoder has {n_layers} layers")
    layers = []
    width = spec.n_encoder_inputs
    for i in range(n_layers):
        w = _array(h5, path, f"encoder/weight_{i}")
        b = _array(h5, path, f"encoder/bias_{i}")
        if w.ndim != 2:
            raise ModelFileError(path, f"malformed model file: '/encoder/weight_{i}' has shape {w.shape}, expected 2-D")
        _shape(path, f"encoder/weight_{i}", w, (w.shape[0], width))
        _shape(path, f"encoder/bias_{i}", b, (w.shape[0],))
        layers.append((w.astype(np.float32, copy=False), b.astype(np.float32, copy=False)))
        width = w.shape[0]
    d = width + 1
    n = spec.n_encoder_inputs
    transform = _array(h5, path, "normalisation/transform")
    mean = _array(h5, path, "normalisation/input_mean")
    std = _array(h5, path, "normalisation/input_std")
    _shape(path, "normalisation/transform", transform, (n, n))
    _shape(path, "normalisation/input_mean", mean, (n,))
    _shape(path, "normalisation/input_std", std, (n,))
    if np.any(std <= 0):
        raise ModelFileError(path, "malformed model file: '/normalisation/input_std' must be positive")
    a = _array(h5, path, "dynamics/A")
    b_mat = _array(h5, path, "dynamics/B")
    c = _array(h5, path, "dynamics/C")
    _shape(path, "dynamics/A", a, (d, d))
    _shape(path, "dynamics/B", b_mat, (d, spec.n_inputs))
    _shape(path, "dynamics/C", c, (d,))
    if c[0] != 1.0 or np.any(c[1:] != 0.0):
        raise ModelFileError(path, "malformed model file: '/dynamics/C' must be [1 0 ... 0]")
    try:
        info = json.loads(str(_attr(h5, path, "/", "info_json")))
    except json.JSONDecodeError as exc:
        raise ModelFileError(path, f"malformed model file: info_json is not valid JSON ({exc})") from None
    if not isinstance(info, dict):
        raise ModelFileError(path, "malformed model file: info_json is not a JSON object")
    try:
        model = KoopmanModel(
            spec=spec, activation=activation, layers=tuple(layers), transform=transform,
            input_mean=mean, input_std=std, A=a, B=b_mat, info=info,
        )
    except ValueError as exc:
        raise ModelFileError(path, f"malformed model file: {exc}") from None
    stored = str(_attr(h5, path, "/", "identity"))
    if stored != model_identity(model):
        raise ModelFileError(path, "damaged model file: its content does not match its recorded identity (SHA-256)")
    return model


__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "ModelFileError", "load_model", "model_identity", "save_model"]
