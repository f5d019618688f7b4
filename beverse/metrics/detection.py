"""nuScenes detection evaluation (docs/PAPER_TO_CODE.md §9.1): a thin wrapper around the official nuscenes-devkit ``DetectionEval``.

The metric itself (mAP, NDS, TP errors) is *not* re-implemented here; install ``nuscenes-devkit`` to use it.
Records come from :func:`beverse.postprocess.detection.to_nuscenes_results`.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable, Mapping

__all__ = ["SUBMISSION_META", "write_submission", "evaluate_nuscenes_detection"]

SUBMISSION_META: dict[str, bool] = {
    "use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False, "use_external": False,
}
DEFAULT_EVAL_CONFIG = "detection_cvpr_2019"
_MISSING_DEVKIT = ("nuScenes detection evaluation needs the official nuscenes-devkit "
                   "(`pip install nuscenes-devkit`); it is not installed")


def write_submission(records_by_sample: Mapping[str, Iterable[Mapping[str, Any]]], path: str | Path,
                     meta: Mapping[str, bool] = SUBMISSION_META) -> Path:
    """Write a nuScenes results JSON ``{"meta": ..., "results": {sample_token: [records]}}``; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"meta": dict(meta), "results": {tok: list(recs) for tok, recs in records_by_sample.items()}}
    path.write_text(json.dumps(payload))
    return path


def evaluate_nuscenes_detection(result_path: str | Path, dataroot: str | Path, output_dir: str | Path,
                                version: str = "v1.0-trainval", eval_set: str = "val",
                                config_name: str = DEFAULT_EVAL_CONFIG, verbose: bool = False) -> dict[str, Any]:
    """Run the devkit ``DetectionEval`` on a results JSON and return its metrics summary
    (keys include ``mean_ap``, ``nd_score``, ``tp_errors``, ``label_ap``).

    Raises ImportError with install instructions when nuscenes-devkit is missing.
    """
    try:
        from nuscenes import NuScenes
        from nuscenes.eval.common.config import config_factory
        from nuscenes.eval.detection.evaluate import DetectionEval
    except ImportError as err:
        raise ImportError(_MISSING_DEVKIT) from err
    nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=verbose)
    evaluator = DetectionEval(nusc, config=config_factory(config_name), result_path=str(result_path),
                              eval_set=eval_set, output_dir=str(output_dir), verbose=verbose)
    return evaluator.main(render_curves=False)
