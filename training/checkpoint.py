"""Save and load a trained `LearnedQuadrotorDynamics`: one file, weights plus JSON metadata.

The file is a ``torch.save`` of a plain dict, read back with ``torch.load(weights_only=True)``
(no pickled code runs on load):

    {"format": "torch_gtddp.learned_quadrotor", "version": 1,
     "metadata": "<JSON text>", "state_dict": {name: tensor}}

The JSON metadata holds the model's kind ("quadrotor", the 16-state
`LearnedQuadrotorDynamics`, or "translational", `LearnedTranslationalDynamics` with its
thrust map), its config (enough to rebuild the module), the feature names and
normalisation, whatever the caller adds (training options, split, losses), a sha256
fingerprint of the training files and the package versions. A file without a kind is a
16-state model (checkpoints written before the translational model existed). `load_model`
rebuilds the module from the config and refuses a file that is truncated or corrupt,
carries another format marker or version, or whose tensors do not fit the config.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import tempfile
from importlib import metadata as importlib_metadata
from pathlib import Path

import torch

from torch_gtddp.training.features import feature_names
from torch_gtddp.training.model import LearnedModelConfig, LearnedQuadrotorDynamics, freeze
from torch_gtddp.training.thrust_map import ThrustMap
from torch_gtddp.training.translational import KIND as TRANSLATIONAL
from torch_gtddp.training.translational import LearnedTranslationalDynamics, TranslationalConfig

MODELS = (LearnedQuadrotorDynamics, LearnedTranslationalDynamics)

FORMAT = "torch_gtddp.learned_quadrotor"
FORMAT_VERSION = 1
_PACKAGES = ("torch-gtddp", "torch", "torchdiffeq", "numpy", "rotorpy")


def fingerprint_files(paths) -> str:
    """sha256 over the files' names and contents, in sorted name order ("sha256:<hex>").

    Args:
        paths: iterable of file paths (the training logs).
    """
    digest = hashlib.sha256()
    for path in sorted(Path(p) for p in paths):
        if not path.is_file():
            raise ValueError(f"paths: {path} is not a file")
        digest.update(path.name.encode() + b"\0")
        digest.update(hashlib.sha256(path.read_bytes()).digest())
    return "sha256:" + digest.hexdigest()


def package_versions() -> dict[str, str]:
    """Installed versions of the packages a checkpoint depends on (None where missing)."""
    versions = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            versions[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def model_metadata(model: LearnedQuadrotorDynamics | LearnedTranslationalDynamics) -> dict:
    """The model's own part of the metadata: kind, config, features, normalisation (and thrust map)."""
    normalization = {
        name: getattr(model, name).detach().cpu().double().tolist()
        for name in ("feature_mean", "feature_scale", "output_mean", "output_scale")
    }
    if isinstance(model, LearnedTranslationalDynamics):
        return {
            "kind": TRANSLATIONAL,
            "config": model.config.to_dict(),
            "vehicle": None,
            "m_v": model.m_v,
            "features": list(model.feature_names),
            "normalization": normalization,
            "thrust_map": None if model.thrust_map is None else model.thrust_map.to_dict(),
        }
    return {
        "kind": "quadrotor",
        "config": model.config.to_dict(),
        "vehicle": model.config.vehicle,
        "m_v": model.m_v,
        "features": list(feature_names(model.config.features)),
        "normalization": normalization,
    }


def save_model(
    model: LearnedQuadrotorDynamics, path: str | Path, metadata: dict | None = None, *, overwrite: bool = False
) -> Path:
    """Write the model and its metadata to one file.

    Args:
        model: the trained model (any dtype/device; stored as float64 on the CPU).
        path: file to write; its folder must exist.
        metadata: JSON-serialisable extras (training options, split, fingerprint, ...);
            the model's config, features, normalisation and package versions are added.
        overwrite: replace an existing file.

    Returns:
        The path written.
    """
    if not isinstance(model, MODELS):
        raise ValueError(
            f"model: expected a LearnedQuadrotorDynamics or LearnedTranslationalDynamics, got {type(model).__name__}"
        )
    path = Path(path)
    if path.exists() and not overwrite:
        raise ValueError(f"path: {path} exists; pass overwrite=True to replace it")
    if not path.parent.is_dir():
        raise ValueError(f"path: folder {path.parent} does not exist")
    full = {"model": model_metadata(model), "versions": package_versions(), **(metadata or {})}
    try:
        text = json.dumps(full, sort_keys=True, allow_nan=False, default=_json_default)
    except (TypeError, ValueError) as error:
        raise ValueError(f"metadata: expected JSON-serialisable finite values: {error}") from error
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "metadata": text,
        "state_dict": {k: v.detach().to("cpu", torch.float64).clone() for k, v in model.state_dict().items()},
    }
    # Write beside the target and rename, so a crash never leaves a half-written checkpoint.
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    os.close(handle)
    try:
        torch.save(payload, temporary)
        os.replace(temporary, path)
    finally:
        if os.path.exists(temporary):
            os.remove(temporary)
    return path


def load_checkpoint(path: str | Path) -> tuple[LearnedQuadrotorDynamics | LearnedTranslationalDynamics, dict]:
    """Read a checkpoint: (model in float64, eval mode, frozen; the metadata dict).

    Raises:
        ValueError naming the path if the file is missing, truncated or corrupt, has another
        format marker or version, or holds tensors that do not fit its config.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"path: {path} is not a file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises several kinds for a damaged zip or pickle
        raise ValueError(f"{path}: not a readable checkpoint (truncated or corrupt file): {error}") from error
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        marker = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise ValueError(f"{path}: not a learned-quadrotor checkpoint (format marker {marker!r}, expected {FORMAT!r})")
    if payload.get("version") != FORMAT_VERSION:
        raise ValueError(
            f"{path}: checkpoint format version {payload.get('version')!r}, this code reads {FORMAT_VERSION}"
        )
    try:
        metadata = json.loads(payload["metadata"])
        kind = metadata["model"].get("kind", "quadrotor")
        if kind == TRANSLATIONAL:
            config = TranslationalConfig.from_dict(metadata["model"]["config"])
            thrust = metadata["model"].get("thrust_map")
            thrust_map = None if thrust is None else ThrustMap.from_dict(thrust)
            expected_features = list(LearnedTranslationalDynamics(config).feature_names)
        elif kind == "quadrotor":
            config = LearnedModelConfig.from_dict(metadata["model"]["config"])
            expected_features = list(feature_names(config.features))
        else:
            raise ValueError(f"unknown model kind {kind!r}")
        state_dict = payload["state_dict"]
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f"{path}: metadata missing or invalid: {error}") from error
    if metadata["model"].get("features") != expected_features:
        raise ValueError(
            f"{path}: features {metadata['model'].get('features')} differ from this code's {expected_features}"
        )
    if kind == TRANSLATIONAL:
        model = LearnedTranslationalDynamics(config, thrust_map)
    else:
        model = LearnedQuadrotorDynamics(config)
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    found = {k: tuple(v.shape) for k, v in state_dict.items()} if isinstance(state_dict, dict) else {}
    if expected != found:
        differences = sorted(set(expected.items()) ^ set(found.items()))[:4]
        raise ValueError(f"{path}: weights do not match the config {config} (first differences: {differences})")
    if not all(torch.isfinite(v).all() for v in state_dict.values()):
        raise ValueError(f"{path}: weights contain NaN or inf")
    model.load_state_dict(state_dict, strict=True)
    return freeze(model), metadata


def load_model(path: str | Path) -> LearnedQuadrotorDynamics | LearnedTranslationalDynamics:
    """Restore a saved model in one call (float64, CPU, eval mode, frozen); see `load_checkpoint`."""
    return load_checkpoint(path)[0]


def _json_default(value):
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, tuple):
        return list(value)
    if isinstance(value, torch.Tensor):
        return value.tolist()
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"non-finite float {value}")
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")
