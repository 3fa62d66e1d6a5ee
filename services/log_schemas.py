"""JSON Schemas of the channels in a job's MCAP log (message encoding ``json``).

Foxglove reads these schemas to type the fields it shows; nothing in Settle validates against them
at run time, the tests do. Conventions that hold on every channel:

- Float arrays are JSON number arrays (never base64) so Foxglove's Plot panel can plot them, e.g.
  ``/experiment/result.e[:]`` against ``.t[:]``. Parallel arrays share one index.
- ``json.dumps(nan)`` writes invalid JSON, so a non-finite float (NaN, +inf, -inf) is written as
  ``null``; the reader turns ``null`` back into NaN (the sign of an infinity is not kept).
- Units are SI and in the field name where it matters: ``_s`` seconds, ``_hz`` hertz, ``_m`` metres.
"""

from __future__ import annotations

import json
from typing import Any

# 2: the /feasibility/batch channel (a batch of verdicts in one message)
LOG_FORMAT_VERSION = 2
# the versions JobLog.resume continues (1 is 2 without the batch channel; a continued log of an
# earlier version says so in a metadata record of the current version)
CONTINUED_VERSIONS = (1, 2)
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"

_NULLABLE_NUMBER = {
    "type": ["number", "null"],
    "description": "null stands for a non-finite value (NaN or +-inf)",
}


def _array(description: str) -> dict[str, Any]:
    return {
        "type": "array",
        "items": _NULLABLE_NUMBER,
        "description": f"{description}; null = non-finite sample",
    }


def _free_object(description: str) -> dict[str, Any]:
    return {"type": "object", "description": description, "additionalProperties": True}


def _message(
    title: str, description: str, properties: dict[str, Any], required: list[str]
) -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": required,
        "additionalProperties": True,
    }


_THETA = {
    "type": ["object", "null"],
    "description": "controller parameter vector of the optimiser; null when not given",
    "properties": {
        "values": _array("parameter values, units as the controller family defines"),
        "names": {"type": "array", "items": {"type": "string"}},
    },
    "required": ["values", "names"],
}

JOB_SPEC = _message(
    "settle.JobSpec",
    "The job specification, written once at the start of the log.",
    {
        "job_id": {"type": "string"},
        "log_format_version": {"type": "integer"},
        "spec": _free_object("the job spec as given (services.jobs.spec)"),
    },
    ["job_id", "log_format_version", "spec"],
)

FRF = _message(
    "settle.Frf",
    "A measured plant FRF P(j 2 pi f) from u (N) to y (m); parallel arrays over frequency.",
    {
        "experiment_id": {"type": "string"},
        "status": {"type": "string", "enum": ["ok", "tripped", "rejected", "error"]},
        "reason": {"type": "string"},
        "frequencies_hz": _array("frequency grid in Hz"),
        "re": _array("real part of P in m/N"),
        "im": _array("imaginary part of P in m/N"),
        "variance": _array("variance of P per frequency in (m/N)^2"),
        "coherence": _array("coherence per frequency (0..1); empty when not estimated"),
        "measurement": {
            "type": ["object", "null"],
            "description": "how it was measured: the hal FrfRequest (excitation, periods, "
            "controller in the loop); null when not given",
        },
        "meta": _free_object("backend metadata"),
    },
    ["experiment_id", "status", "frequencies_hz", "re", "im", "variance"],
)

EXPERIMENT_REQUEST = _message(
    "settle.ExperimentRequest",
    "One motion experiment as sent to the axis (hal.messages.ExperimentRequest; SOS filters as "
    "nested arrays of rows [b0 b1 b2 1 a1 a2]).",
    {
        "index": {"type": "integer", "description": "0-based order of the experiment in the job"},
        "experiment_id": {"type": "string"},
        "controller": _free_object("controller description (DESIGN.md 3.2)"),
        "trajectory": _free_object("moves, start_m, lead_in_s"),
        "repetitions": {"type": "integer"},
        "channels": {"type": "array", "items": {"type": "string"}},
        "limits": _free_object("safety limits: max_abs_e_m, max_abs_u_n, max_duration_s"),
        "seed": {"type": "integer"},
        "noise": {"type": "boolean"},
    },
    ["index", "experiment_id", "controller", "trajectory"],
)

EXPERIMENT_RESULT = _message(
    "settle.ExperimentResult",
    "Outcome of one experiment with its full traces as parallel arrays over samples t.",
    {
        "index": {"type": "integer", "description": "0-based order, same as the request"},
        "experiment_id": {"type": "string"},
        "status": {"type": "string", "enum": ["ok", "tripped", "rejected", "error"]},
        "reason": {"type": "string"},
        "field": {"type": "string"},
        "trip_sample": {"type": ["integer", "null"]},
        "fs_hz": {"type": "number", "description": "sample rate in Hz"},
        "theta": _THETA,
        "t": _array("sample time in s from the start of the experiment"),
        "r": _array("reference position in m"),
        "y": _array("measured position in m"),
        "e": _array("servo error r - y in m"),
        "u": _array("total plant input in N"),
        "u_ff": _array("feedforward part of u in N"),
        "segments": {
            "type": "array",
            "description": "per move: [start, end_of_motion, end_of_dwell] sample indices",
            "items": {"type": "array", "items": {"type": "integer"}},
        },
        "duration_s": {"type": "number"},
        "metrics": {
            "type": "object",
            "description": "trace metrics, e.g. worst_settling_time_s (s), J_m (m)",
            "additionalProperties": _NULLABLE_NUMBER,
        },
        "meta": _free_object("backend metadata"),
    },
    ["index", "experiment_id", "status", "fs_hz", "t", "r", "y", "e", "u", "u_ff", "segments"],
)

FEASIBILITY = _message(
    "settle.Feasibility",
    "The FRF-based feasibility verdict on one candidate, also for those that get no experiment.",
    {
        "theta": _THETA,
        "accepted": {"type": "boolean"},
        "reasons": {
            "type": "array",
            "items": {"type": "string"},
            "description": "why it was rejected (or notes when accepted)",
        },
        "details": _free_object("margins and check values, e.g. modulus margin in dB"),
    },
    ["theta", "accepted", "reasons"],
)

FEASIBILITY_BATCH = _message(
    "settle.FeasibilityBatch",
    "The feasibility verdicts on candidates checked together, as columns of one length (row i "
    "is one candidate's /feasibility record: read back as one record each). The tuner screens "
    "~100 candidates per experiment; a message each cost ~10 us of the MCAP writer's Python.",
    {
        "theta_names": {"type": "array", "items": {"type": "string"}},
        "theta": {
            "type": "array",
            "items": _array("one candidate's parameter values, units as the family defines"),
        },
        "accepted": {"type": "array", "items": {"type": "boolean"}},
        "reasons": {
            "type": "array",
            "items": {"type": "array", "items": {"type": "string"}},
            "description": "per candidate: why it was rejected (or notes when accepted)",
        },
        "details": {
            "type": ["array", "null"],
            "items": _free_object("margins and check values, e.g. the certificate's label"),
            "description": "per candidate; null = none for the whole batch",
        },
    },
    ["theta_names", "theta", "accepted", "reasons", "details"],
)

OPTIMIZER_ITERATION = _message(
    "settle.OptimizerIteration",
    "Progress of the cascaded tuner after one iteration.",
    {
        "iteration": {"type": "integer"},
        "tau_lo_s": {**_NULLABLE_NUMBER, "description": "lower end of the tau interval in s"},
        "tau_hi_s": {**_NULLABLE_NUMBER, "description": "upper end of the tau interval in s"},
        "best_j_m": {**_NULLABLE_NUMBER, "description": "best J found so far in m; null = none"},
        "best_theta": _THETA,
        "counts": {
            "type": "object",
            "description": "counters, e.g. experiments, infeasible, cache_hits",
            "additionalProperties": {"type": "integer"},
        },
        "extra": _free_object("optimiser-specific state"),
    },
    ["iteration", "tau_lo_s", "tau_hi_s", "best_j_m", "counts"],
)

JOB_RESULT = _message(
    "settle.JobResult",
    "The final result of the job.",
    {"result": _free_object("tuned theta, settling time, baselines, ...")},
    ["result"],
)

EVENT = _message(
    "settle.Event",
    "A free-form progress or log event.",
    {
        "kind": {"type": "string", "description": "e.g. started, paused, resumed, error"},
        "message": {"type": "string"},
        "data": _free_object("event payload"),
    },
    ["kind", "message"],
)

TOPIC_SPEC = "/job/spec"
TOPIC_FRF = "/frf"
TOPIC_REQUEST = "/experiment/request"
TOPIC_RESULT = "/experiment/result"
TOPIC_FEASIBILITY = "/feasibility"
TOPIC_FEASIBILITY_BATCH = "/feasibility/batch"
TOPIC_ITERATION = "/optimizer/iteration"
TOPIC_JOB_RESULT = "/result"
TOPIC_EVENT = "/event"

CHANNEL_SCHEMAS: dict[str, dict[str, Any]] = {
    TOPIC_SPEC: JOB_SPEC,
    TOPIC_FRF: FRF,
    TOPIC_REQUEST: EXPERIMENT_REQUEST,
    TOPIC_RESULT: EXPERIMENT_RESULT,
    TOPIC_FEASIBILITY: FEASIBILITY,
    TOPIC_FEASIBILITY_BATCH: FEASIBILITY_BATCH,
    TOPIC_ITERATION: OPTIMIZER_ITERATION,
    TOPIC_JOB_RESULT: JOB_RESULT,
    TOPIC_EVENT: EVENT,
}
"""Topic -> JSON Schema, in the order the channels are registered."""


def schema_name(topic: str) -> str:
    """The schema name Foxglove shows for ``topic`` (the schema's title)."""
    return CHANNEL_SCHEMAS[topic]["title"]


def schema_bytes(topic: str) -> bytes:
    """The schema of ``topic`` as stored in the MCAP Schema record."""
    return json.dumps(CHANNEL_SCHEMAS[topic], separators=(",", ":")).encode()
