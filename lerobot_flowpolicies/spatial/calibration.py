"""Camera calibration for datasets that do not carry it per frame (real depth-camera recordings).

File format (JSON, OpenCV convention: x right, y down, z forward; metres)::

    {
      "convention": "opencv",
      "cameras": {
        "front": {
          "intrinsics": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
          "world_from_camera": [[r11, r12, r13, tx], [r21, r22, r23, ty], [r31, r32, r33, tz], [0, 0, 0, 1]]
        }
      }
    }

Intrinsics are for the image resolution stored in the dataset. A policy trained with
``calibration_file`` keeps a copy of its content in its config (``calibration``), used wherever the
file is absent (see ``resolve_fixed_calibration``).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np


class CalibrationError(ValueError):
    pass


def _matrix(x, where: str, what: str) -> np.ndarray:
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as e:  # ragged nested lists, strings
        raise CalibrationError(f"{where}: {what} must be a matrix of numbers, found {x!r}") from e


def validate_intrinsics(k, where: str) -> np.ndarray:
    k = _matrix(k, where, "intrinsics")
    if k.shape[-2:] != (3, 3):
        raise CalibrationError(f"{where}: intrinsics must be 3x3, got shape {k.shape}")
    if not np.isfinite(k).all():
        raise CalibrationError(
            f"{where}: intrinsics must be finite, found {int((~np.isfinite(k)).sum())} NaN/inf values"
        )
    if (k[..., 0, 0] <= 0).any() or (k[..., 1, 1] <= 0).any():
        raise CalibrationError(
            f"{where}: focal lengths fx, fy must be > 0, got {k[..., 0, 0]}, {k[..., 1, 1]}"
        )
    return k


def validate_extrinsics(t, where: str) -> np.ndarray:
    t = _matrix(t, where, "world_from_camera")
    if t.shape[-2:] != (4, 4):
        raise CalibrationError(f"{where}: world_from_camera must be 4x4, got shape {t.shape}")
    if not np.isfinite(t).all():
        raise CalibrationError(
            f"{where}: world_from_camera must be finite, found {int((~np.isfinite(t)).sum())} NaN/inf values"
        )
    if not np.allclose(t[..., 3, :], [0, 0, 0, 1], atol=1e-4):
        raise CalibrationError(
            f"{where}: world_from_camera last row must be [0, 0, 0, 1], got {t[..., 3, :]}"
        )
    rot = t[..., :3, :3]
    gram = np.einsum("...ji,...jk->...ik", rot, rot)
    if not np.allclose(gram, np.eye(3), atol=1e-3):
        dev = float(np.abs(gram - np.eye(3)).max())
        raise CalibrationError(
            f"{where}: world_from_camera rotation must be orthonormal (R^T R = I), found max |R^T R - I| = {dev:.3g}"
        )
    return t


def load_calibration_file(path: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """-> {camera: {"intrinsics": (3, 3), "extrinsics": (4, 4)}} (validated)."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"calibration file {str(path)!r} does not exist")
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CalibrationError(f"calibration file {str(path)!r} is not valid JSON: {e}") from e
    return parse_calibration(raw, where=str(path))


def parse_calibration(raw: dict, where: str = "calibration") -> dict[str, dict[str, np.ndarray]]:
    if not isinstance(raw, dict):
        raise CalibrationError(
            f"{where}: expected a JSON object with a 'cameras' mapping, found {type(raw).__name__}"
        )
    if raw.get("convention", "opencv") != "opencv":
        raise CalibrationError(
            f"{where}: only the 'opencv' convention is supported, got {raw.get('convention')!r}"
        )
    cams = raw.get("cameras")
    if not isinstance(cams, dict) or not cams:
        found = "{}" if isinstance(cams, dict) else f"{type(cams).__name__} (top-level keys {sorted(raw)})"
        raise CalibrationError(
            f"{where}: expected a non-empty 'cameras' mapping of camera name -> intrinsics / world_from_camera, "
            f"found {found}"
        )
    out = {}
    for name, cal in cams.items():
        for field in ("intrinsics", "world_from_camera"):
            if not isinstance(cal, dict) or field not in cal:
                found = sorted(cal) if isinstance(cal, dict) else type(cal).__name__
                raise CalibrationError(f"{where}: camera {name!r} needs {field!r}, found {found}")
        out[name] = {
            "intrinsics": validate_intrinsics(cal["intrinsics"], f"{where}: camera {name!r}"),
            "extrinsics": validate_extrinsics(cal["world_from_camera"], f"{where}: camera {name!r}"),
        }
    return out


def calibration_to_json(parsed: dict[str, dict[str, np.ndarray]]) -> dict:
    """Parsed calibration -> the file format's JSON object (plain lists of floats, draccus/JSON-safe)."""
    return {
        "convention": "opencv",
        "cameras": {
            name: {"intrinsics": cal["intrinsics"].tolist(), "world_from_camera": cal["extrinsics"].tolist()}
            for name, cal in parsed.items()
        },
    }


def resolve_fixed_calibration(calibration: dict | None, calibration_file: str | None) -> dict | None:
    """The fixed calibration a policy uses, as the file format's JSON object (so config.json can carry it).

    ``calibration_file`` is read when it exists; otherwise the inline ``calibration`` stands in: the
    copy saved with a checkpoint trained from that file, so the policy loads on a robot computer that
    does not have the training machine's file. Validated either way; None when neither is given.
    """
    log = logging.getLogger(__name__)
    if calibration_file and Path(calibration_file).is_file():
        resolved = calibration_to_json(load_calibration_file(calibration_file))
        if (
            calibration is not None
            and calibration_to_json(parse_calibration(calibration, "inline calibration")) != resolved
        ):
            log.warning(
                "calibration file %s differs from the calibration saved in the policy config; using the file",
                calibration_file,
            )
        return resolved
    if calibration is not None:
        where = "the policy config's 'calibration'" + (
            f" (saved copy of {calibration_file})" if calibration_file else ""
        )
        resolved = calibration_to_json(parse_calibration(calibration, where=where))
        if calibration_file:
            log.info(
                "calibration file %s not found; using the copy saved in the policy config", calibration_file
            )
        return resolved
    if calibration_file:
        raise CalibrationError(
            f"calibration file {str(calibration_file)!r} does not exist, and the policy config has no saved "
            "'calibration' copy to use instead"
        )
    return None
