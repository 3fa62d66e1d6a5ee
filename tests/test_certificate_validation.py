"""The `make test` subset of the certificate validation (issue 15): one population machine no
other test uses, FRFs measured through the HAL sim backend as a job measures them, truth from the
true linearised model. The full run is the command in the README."""

from __future__ import annotations

import json

from optimizer.studies.certificate_validation import main, validate_machine


def test_no_unstable_or_over_bound_accepts_on_an_unseen_machine() -> None:
    out = validate_machine("wb-103", 150, seed=3)
    assert out["unstable_accepts"] == 0
    assert out["s_bound_accepts"] == 0
    for s in out["specs"]:
        for box in ("widened", "box"):
            c = s[box]
            assert c["accepted"] + c["false_rejects"] >= c["truly_feasible"]
            if s["spec"] == "job" and c["accepted"]:
                assert c["true_peak_s_db_max_accepted"] <= 6.02 + 0.5
    # conservatism is bounded (measured 0.05 / 0.11 here; the certificate before the centred
    # disks and the arc interpolation rejected 15-24 % in the job box); the stability spec
    # gains most from the arcs deciding phase steps at modes (0.09 / 0.10 here)
    assert out["false_reject_rate_box"] <= 0.10
    assert out["false_reject_rate_widened"] <= 0.25
    stab = {s["spec"]: s for s in out["specs"]}["stability"]
    assert stab["box"]["false_reject_rate"] <= 0.15
    job = {s["spec"]: s for s in out["specs"]}["job"]["box"]
    assert sum(job["false_reject_reasons"].values()) == job["false_rejects"]
    assert out["plant"]["plant_type"].startswith(("1 integrator", "2 integrators"))


def test_command_prints_one_json_line(capsys) -> None:
    main(["--machines", "wb-104", "--candidates", "20", "--json"])
    line = capsys.readouterr().out.strip()
    assert "\n" not in line
    d = json.loads(line)
    m = d["machines"]["wb-104"]
    assert {"unstable_accepts", "s_bound_accepts", "false_reject_rate_widened",
            "false_reject_rate_box", "specs"} <= set(m)  # fmt: skip
    assert [s["spec"] for s in m["specs"]] == ["stability", "job"]
