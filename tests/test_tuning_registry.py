"""The tuning-method interface: a family added by one module + one registry line runs a real job
end to end over the HAL; the spec's controller section is each family's own; nothing in the
services chooses behaviour by family name."""

from __future__ import annotations

import ast
import shutil
from pathlib import Path

import numpy as np
import pytest

from optimizer.feasibility.checkers import lti_checker
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.frf_data import Frd, sos_frequency_response
from optimizer.tuning import registry
from services.embedded import EmbeddedAxis
from services.jobs.connectors import HalConnector
from services.jobs.manager import JobManager
from services.jobs.spec import JobSpec, SpecError, parse_logged_spec, parse_spec
from services.mcap_log import read_log
from tests.discrete_pid_family import DiscretePidFamily, DiscretePidTuning
from tests.embedded_job import run_job
from tests.process_helpers import executions

REPO = Path(__file__).resolve().parents[1]

registry.register(DiscretePidTuning)  # the one registry line


def test_a_registered_family_owns_its_spec_section() -> None:
    spec = parse_spec({"controller": {"family": "discrete-pid"}})
    assert spec.baselines == ["fba"] and spec.controller.n_parameters == 3
    with pytest.raises(SpecError, match=r"controller\.lower: the discrete-pid family .* has 3"):
        parse_spec({"controller": {"family": "discrete-pid", "lower": [1, 2], "upper": [3, 4]}})
    # a field of another family is not one of this family's
    with pytest.raises(SpecError, match=r"controller\.parallel_lag: Extra inputs"):
        parse_spec({"controller": {"family": "discrete-pid", "parallel_lag": False}})
    with pytest.raises(SpecError, match=r"baselines: 'ls' is not a baseline of the discrete-pid"):
        parse_spec({"controller": {"family": "discrete-pid"}, "baselines": ["ls"]})
    with pytest.raises(SpecError, match=r"controller\.family: unknown family 'nope'"):
        parse_spec({"controller": {"family": "nope"}})
    schema = JobSpec.model_json_schema()
    sections = [
        schema["$defs"][r["$ref"].rsplit("/", 1)[1]] if "$ref" in r else r
        for r in schema["properties"]["controller"]["oneOf"]
    ]
    families = {s["properties"]["family"]["const"] for s in sections}
    assert {"pid", "higs", "discrete-pid"} <= families


def test_old_pid_sections_with_the_former_shared_keys_still_parse() -> None:
    """Job files and logs of the first release carried the higs keys in every section."""
    old = {"family": "pid", "search": "shape", "parallel_lag": True,
           "plant_uncertainty": 1.0 / 3.0, "df_robustness": False}  # fmt: skip
    assert parse_spec({"controller": old}).controller == parse_spec({}).controller
    with pytest.raises(SpecError, match=r"controller\.df_robustness"):
        parse_spec({"controller": {**old, "df_robustness": True}})


def test_a_new_family_runs_a_real_job_over_the_hal(tmp_path) -> None:
    n = 24
    spec = {
        "axis": {"machine": "wb-002", "endpoint": "embedded"},
        "controller": {"family": "discrete-pid"},
        "task": {"dwell_s": 0.03, "validation_dwell_s": 0.06},
        "budget": {"max_experiments": n, "max_experiments_per_tau": n},
    }
    job_id, result, log = run_job(tmp_path, "wb-002", spec)
    assert list(result["controllers"]) == ["ESC", "FBA"]
    assert result["theta_names"] == ["kp", "ki", "kd"]
    esc = result["controllers"]["ESC"]
    assert esc["status"] == "ok" and esc["experiments"] == result["tuner"]["experiments"] <= n
    assert esc["pid"] is None  # not a PID + low-pass: tables and loop plots skip it
    # every experiment ran exactly the family's section for its logged theta, and each passed
    # the LTI certificate on the logged FRF (recomputed here, not read back)
    plant, second = (
        Frd(x.result.frequencies_hz, x.result.response, x.result.variance)
        for x in (log.frf, log.second_frf)
    )
    lo, hi = np.array(result["box"]["lower"]), np.array(result["box"]["upper"])
    fam = DiscretePidFamily(result["fs_hz"], lo, hi)
    tuned = [x for x in log.experiments if x.theta is not None]
    assert len(tuned) >= n // 2
    thetas = np.array([x.theta for x in tuned])
    verdict = lti_checker(FeasibilitySpec(), second=second)(plant, fam, thetas)
    assert verdict.feasible.all()
    for x in tuned:
        np.testing.assert_allclose(x.request.controller.c_pre, fam.sections(x.theta[None, :])[0])
    # the controller the drive ran is C(z) = kp + ki Ts/(1 - 1/z) + kd (1 - 1/z)/Ts
    kp, ki, kd = thetas[0]
    f = np.array([5.0, 50.0, 500.0])
    zi = np.exp(-2j * np.pi * f / result["fs_hz"])
    ts = 1.0 / result["fs_hz"]
    c = kp + ki * ts / (1 - zi) + kd * (1 - zi) / ts
    got = sos_frequency_response(tuned[0].request.controller.c_pre, f, result["fs_hz"])
    np.testing.assert_allclose(got, c, rtol=1e-12)


def test_no_family_name_chooses_behaviour_in_services() -> None:
    """The runner, API and CLI are generic: no comparison, membership test or ``choices`` list
    in ``services/`` names a registered family (docs and help texts may)."""
    names = set(registry.families())
    found = []
    for path in sorted((REPO / "services").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Compare):
                parts = [node.left, *node.comparators]
            elif isinstance(node, ast.keyword) and node.arg == "choices":
                parts = [node.value]
            else:
                continue
            consts = {
                c.value for part in parts for c in ast.walk(part)
                if isinstance(c, ast.Constant) and isinstance(c.value, str)
            }  # fmt: skip
            if consts & names:
                found.append(f"{path.relative_to(REPO)}:{node.lineno}: {sorted(consts & names)}")
    assert found == [], "\n".join(found)


def test_a_log_of_an_earlier_pipeline_is_read_and_refused_safely_on_resume(tmp_path) -> None:
    """``tests/data/pre_interface_job.mcap``: a job of the release before the tuning-method
    interface (pid family, the former shared controller keys in its spec, one FRF), killed
    with 6 experiments logged. Its spec still parses, as that release ran it (one
    identification). Its baselines were certified by the former certificate (issue 15
    changed it), so the pipeline now asks for other validation requests: the resume must
    refuse at the first one that differs, run nothing on the axis and leave the log as it
    was. (Before the certificate change the same log resumed to a fresh job's result.)"""
    log = tmp_path / "runs" / "old" / "job.mcap"
    log.parent.mkdir(parents=True)
    shutil.copy(REPO / "tests" / "data" / "pre_interface_job.mcap", log)
    old = read_log(log)
    assert old.result is None and len(old.experiments) == 6 and old.second_frf is None
    assert old.spec["controller"]["parallel_lag"] is True  # the former shared keys
    spec = parse_logged_spec(old.spec)
    assert spec.frf.second_amplitude_ratio is None and spec.controller.family == "pid"
    assert parse_spec(old.spec).frf.second_amplitude_ratio == 0.5  # a new job's default
    with EmbeddedAxis("wb-003") as node:
        mgr = JobManager(tmp_path / "runs", HalConnector(endpoint=node.endpoint))
        try:
            before = executions(node)
            job_id = mgr.resume_from_log(log)
            assert mgr.wait(job_id, 120) == "failed"
            assert "was a different request" in mgr.get(job_id)["error"]
            assert executions(node) == before
        finally:
            mgr.close()
    again = read_log(log)
    assert [x.request.experiment_id for x in again.experiments] == [
        x.request.experiment_id for x in old.experiments
    ]
