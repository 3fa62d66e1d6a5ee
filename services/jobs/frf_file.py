"""A job's FRF read from a file instead of measured: a job log or an ``.npz``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hal.messages import FrfResult
from services.jobs.errors import JobFailed
from services.jobs.spec import JobSpec, SpecError
from services.mcap_log import read_log

__all__ = ["frf_from_file", "confine_frf_file"]


def confine_frf_file(spec: JobSpec, data_dir: Path) -> JobSpec:
    """``spec`` with ``frf.file`` resolved against ``data_dir`` (relative paths are relative to
    it); :class:`SpecError` on ``frf.file`` when the resolved path (symlinks followed) lies
    outside it. The message does not say whether such a file exists: a service must not let
    its callers probe its file system."""
    if spec.frf.file is None:
        return spec
    root = Path(data_dir).resolve()
    path = (root / spec.frf.file).resolve()
    if not path.is_relative_to(root) or path == root:
        raise SpecError(
            [("frf.file", "must name a file inside the service's data directory (a path "
              "relative to it)")]
        )  # fmt: skip
    return spec.model_copy(update={"frf": spec.frf.model_copy(update={"file": str(path)})})


def frf_from_file(path: str, experiment_id: str) -> FrfResult:
    """The FRF of a job log (``.mcap``, its latest ``/frf``) or an ``.npz`` with
    ``frequencies_hz`` (Hz), ``response`` (complex, m/N) and optionally ``variance``."""
    p = Path(path)
    if not p.exists():
        raise JobFailed(f"frf.file: {path} does not exist")
    if p.suffix == ".mcap":
        logged = read_log(p).frf
        if logged is None:
            raise JobFailed(f"frf.file: {path} holds no FRF")
        return logged.result.model_copy(update={"experiment_id": experiment_id})
    if p.suffix == ".npz":
        with np.load(p) as z:
            try:
                f, resp = np.asarray(z["frequencies_hz"], float), np.asarray(z["response"], complex)
            except KeyError as exc:
                raise JobFailed(f"frf.file: {path} lacks {exc}") from None
            var = np.asarray(z["variance"], float) if "variance" in z else np.zeros(0)
        return FrfResult(
            experiment_id=experiment_id, status="ok", frequencies_hz=f, response=resp,
            variance=var,
        )  # fmt: skip
    raise JobFailed(f"frf.file: {path}: expected a .mcap job log or an .npz file")
