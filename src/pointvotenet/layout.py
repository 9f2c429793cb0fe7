"""Where things live in a run folder and in a model-set folder: every file name is spelled here.

A *run folder* is what ``pointvotenet train --object ID`` writes for one object:

- ``best.pt``: the checkpoint of the best epoch (network, object model, config);
- ``last.pt``: the checkpoint of the last epoch, with the optimiser state (``--resume``);
- ``config.yaml``: the run's config, as the checkpoints hold it;
- ``metrics.jsonl``: one line of loss and validation accuracies per epoch;
- ``validation_frames.json``: the training frames held out for validation (calibration uses them);
- ``calibration.json``: the calibrated detection threshold (``max_l_loc``) and acceptor
  (``acceptor``, :mod:`pointvotenet.detection.acceptance`), the epoch of the checkpoint they hold for,
  and what they were chosen from (written by calibration only; removed when training starts
  afresh; read by :func:`stored_calibration`).

A *model set* is what ``pointvotenet train --objects ...`` writes: one run folder per object,
``obj_000001/`` ..., beside ``models.json``, which names the dataset, the preset and the
objects finished so far.
"""
from __future__ import annotations

import json
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

from pointvotenet import atomic
from pointvotenet.errors import InputError

BEST = "best.pt"
LAST = "last.pt"
CONFIG = "config.yaml"
METRICS = "metrics.jsonl"
VALIDATION_FRAMES = "validation_frames.json"
CALIBRATION = "calibration.json"
MANIFEST = "models.json"
_RUN_NAME = re.compile(r"obj_(\d{6})")


@dataclass(frozen=True)
class RunFolder:
    """The files of one run folder."""

    root: Path

    @property
    def best(self) -> Path:
        return self.root / BEST

    @property
    def last(self) -> Path:
        return self.root / LAST

    @property
    def config(self) -> Path:
        return self.root / CONFIG

    @property
    def metrics(self) -> Path:
        return self.root / METRICS

    @property
    def validation_frames(self) -> Path:
        return self.root / VALIDATION_FRAMES

    @property
    def calibration(self) -> Path:
        return self.root / CALIBRATION


@dataclass(frozen=True)
class ModelSet:
    """A folder of run folders, one per object, and its manifest."""

    root: Path

    def run(self, obj_id: int) -> RunFolder:
        return RunFolder(self.root / f"obj_{obj_id:06d}")

    @property
    def manifest(self) -> Path:
        return self.root / MANIFEST

    def runs(self) -> dict[int, RunFolder]:
        """The run folders present, by object id (whether or not they are complete)."""
        if not self.root.is_dir():
            return {}
        found = {}
        for child in sorted(self.root.iterdir()):
            match = _RUN_NAME.fullmatch(child.name)
            if match and child.is_dir():
                found[int(match.group(1))] = RunFolder(child)
        return found

    def read_manifest(self) -> dict:
        if not self.manifest.is_file():
            return {}
        try:
            data = json.loads(self.manifest.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise InputError("is not valid JSON; expected a model-set manifest", self.manifest) from None
        if not isinstance(data, dict):
            raise InputError("expected a JSON object", self.manifest)
        return data

    def write_manifest(self, data: dict) -> None:
        atomic.write_text(self.manifest, json.dumps(data, indent=1, sort_keys=True) + "\n")


def is_model_set(path: str | Path) -> bool:
    """Does the folder look like a model set (a manifest, or object run folders and no run of its own)?"""
    path = Path(path)
    if not path.is_dir() or (path / BEST).is_file():
        return False
    return (path / MANIFEST).is_file() or bool(ModelSet(path).runs())


def is_run_folder(path: str | Path) -> bool:
    """Does the folder hold a run of one object (a checkpoint or its config)?"""
    path = Path(path)
    return path.is_dir() and any((path / name).is_file() for name in (BEST, LAST, CONFIG))


def check_output_kind(path: str | Path, kind: str) -> None:
    """Refuse, before any work, an output that exists and is not a folder of ``kind``
    (``"run"`` or ``"model set"``): a file, or a folder of the other kind.

    Raises:
        InputError: naming the path, what it is and what was expected.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"exists and is not a folder; expected a {kind} folder", path)
    if kind == "run" and is_model_set(path):
        raise InputError("is a model set (train --objects); a run of one object needs a folder of its own", path)
    if kind == "model set" and is_run_folder(path):
        raise InputError("is the run folder of one object (train --object); a model set needs a folder of its own",
                         path)


def stored_calibration(run: RunFolder, epoch: int, loss: str = "l_loc") -> tuple[float, dict | None] | None:
    """The threshold ``calibration.json`` holds for the checkpoint of ``epoch`` and for
    ``loss``, what l_loc is (:func:`~pointvotenet.config.loss_name`; a report without one,
    written before the depth comparison, was calibrated on the plain l_loc), and its acceptor
    (:meth:`~pointvotenet.detection.acceptance.Acceptor.to_json`, None when it has none).

    None when the run has no calibration, or (with a warning) when it was calibrated for
    another checkpoint, as after training resumed, or for another loss; the threshold is
    ``inf`` when calibration found none that separates.
    """
    path = run.calibration
    if not path.is_file():
        return None
    try:
        report = json.loads(path.read_text())
        value = report["max_l_loc"]
        calibrated_epoch, calibrated_loss = int(report["checkpoint_epoch"]), str(report.get("loss", "l_loc"))
        threshold = float("inf") if value is None else float(value)
        acceptor = report.get("acceptor")
        if acceptor is not None and not isinstance(acceptor, dict):
            raise TypeError
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError):
        raise InputError("expected the JSON report of 'pointvotenet calibrate' with max_l_loc and checkpoint_epoch; "
                         "delete it or run 'pointvotenet calibrate' again", path) from None
    if not threshold > 0:
        raise InputError(f"max_l_loc must be positive, got {threshold}", path)
    if calibrated_loss != loss:
        warnings.warn(f"{path}: calibrated for the loss {calibrated_loss}, not the {loss} of this config; "
                      f"its threshold is not used: run 'pointvotenet calibrate'", stacklevel=3)
        return None
    if calibrated_epoch != epoch:
        warnings.warn(f"{path}: calibrated for the checkpoint of epoch {calibrated_epoch}, not this one of epoch {epoch}; "
                      f"its threshold is not used: run 'pointvotenet calibrate'", stacklevel=3)
        return None
    return threshold, acceptor
