"""Replay backend: an axis that answers experiments from a recorded job instead of a machine.

Built from plain data (the services layer reads the MCAP log; hal never imports services): the
axis info to serve, and tables from a canonical request key to the logged result.

Matching rule (what "the same request" means here):

- The key covers everything that determines the trace: controller, trajectory, repetitions,
  seed, noise and the *effective* trip limits (the request's limits clipped to this axis's hard
  limits, as the node clips them before the backend sees the request).
- It does not cover ``experiment_id``: a re-run of a job that names its experiments differently
  (another job id) still matches, and the answer carries the new id.
- It does not cover ``channels``: a logged result answers any request whose channels it captured,
  with the channels not asked for emptied, as a live axis would; a request for a channel the log
  lacks is rejected with field ``channels``.
- Floats are compared exactly (the log stores them as shortest round-trip decimals, so a logged
  request reproduces its key bit for bit); a controller differing in the last bit is a miss.

A request with no logged match gets status ``rejected``, field ``request``, reason
``not in replay log``. The same holds for FRF requests against the logged measurements.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping
from typing import Any, TypeVar

import numpy as np

from hal import safety
from hal.axis import Axis
from hal.messages import (
    ALL_CHANNELS,
    AxisInfo,
    ExperimentRequest,
    ExperimentResult,
    FrfRequest,
    FrfResult,
    HardLimits,
)
from hal.safety import Rejected

NOT_IN_LOG = "not in replay log"
_KEY_EXCLUDE = {"experiment_id", "channels", "schema_version"}


def _plain(obj: Any) -> Any:
    """JSON-ready form of a model dump; arrays as nested lists of exact floats."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return {"dtype": obj.dtype.str, "shape": list(obj.shape), "v": obj.tolist()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if isinstance(obj, float) and obj != obj:
        return "nan"
    return obj


def _digest(body: Mapping[str, Any]) -> str:
    text = json.dumps(_plain(dict(body)), sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


def request_key(req: ExperimentRequest | FrfRequest, hard: HardLimits) -> str:
    """Canonical key (sha256 hex) of an experiment or FRF request; see the module docstring."""
    limits = safety.clip_limits(req.limits, hard)
    body = req.model_dump(mode="python", exclude=_KEY_EXCLUDE)
    body["limits"] = limits.model_dump(mode="python")
    return _digest(body)


#: an FRF request is keyed exactly as an experiment request
frf_key = request_key

R = TypeVar("R", ExperimentResult, FrfResult)


def experiment_table(
    pairs: Iterable[tuple[ExperimentRequest | FrfRequest, R]], hard: HardLimits
) -> dict[str, R]:
    """Key -> result for logged (request, result) pairs; the first of equal requests wins
    (a deterministic axis gives them the same trace; a noisy real one: the earliest is kept)."""
    table: dict[str, R] = {}
    for req, res in pairs:
        table.setdefault(request_key(req, hard), res)
    return table


#: the FRF table is built as the experiment table
frf_table = experiment_table


def _captured(res: ExperimentResult) -> set[str]:
    """Channels the logged result holds: those with the full trace length."""
    sizes = {c: getattr(res, c).size for c in ALL_CHANNELS}
    n = max(sizes.values())
    if n == 0:
        return set(ALL_CHANNELS)  # rejected / error results carry no trace at all
    return {c for c, s in sizes.items() if s == n}


class ReplayAxis(Axis):
    """An :class:`~hal.axis.Axis` answering from ``experiments`` / ``frfs`` (key -> result).

    ``info`` is served as given (backend ``replay`` by convention); its hard limits must be the
    ones the tables were keyed with (:func:`experiment_table` / :func:`frf_table`).
    """

    def __init__(
        self,
        info: AxisInfo,
        experiments: Mapping[str, ExperimentResult],
        frfs: Mapping[str, FrfResult] | None = None,
    ) -> None:
        super().__init__()
        self._info = info
        self._experiments = dict(experiments)
        self._frfs = dict(frfs or {})
        self.hits = 0
        self.misses = 0

    def info(self) -> AxisInfo:
        meta = dict(self._info.meta, replay_experiments=len(self._experiments))
        return self._info.model_copy(update={"state": self.state.value, "meta": meta})

    def run_experiment(self, req: ExperimentRequest) -> ExperimentResult:
        self.require_active()
        logged = self._experiments.get(request_key(req, self._info.hard_limits))
        if logged is None:
            return self._miss(ExperimentResult, req.experiment_id, "request", NOT_IN_LOG)
        captured = _captured(logged)
        missing = [c for c in req.channels if c not in captured]
        if missing:
            reason = f"{', '.join(missing)} {NOT_IN_LOG}"
            return self._miss(ExperimentResult, req.experiment_id, "channels", reason)
        self.hits += 1
        empty = {c: np.zeros(0) for c in ALL_CHANNELS if c not in req.channels}
        meta = dict(logged.meta, replayed_from=logged.experiment_id)
        return logged.model_copy(update={"experiment_id": req.experiment_id, "meta": meta, **empty})

    def measure_frf(self, req: FrfRequest) -> FrfResult:
        self.require_active()
        logged = self._frfs.get(frf_key(req, self._info.hard_limits))
        if logged is None:
            return self._miss(FrfResult, req.experiment_id, "request", NOT_IN_LOG)
        self.hits += 1
        meta = dict(logged.meta, replayed_from=logged.experiment_id)
        return logged.model_copy(update={"experiment_id": req.experiment_id, "meta": meta})

    def _miss(self, result_type: type, experiment_id: str, field: str, reason: str) -> Any:
        """A request the log cannot answer: counted, and rejected naming the field."""
        self.misses += 1
        return Rejected(field, reason).as_result(result_type, experiment_id)

    def abort(self) -> None:
        """Nothing runs for longer than a table lookup: nothing to stop."""
