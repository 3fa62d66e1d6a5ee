"""The FRF check on FRFs measured like a tuning job does (noise, friction), 2000 candidates."""

from optimizer.studies.feasibility_study import run


def test_no_unstable_loop_judged_stable_on_measured_frfs():
    r = run(n_per_machine=400)
    assert r["candidates"] == 2000
    assert r["false_accept"] == 0
    # the guarantee costs conservatism, but the check must still accept most stable loops
    assert r["true_accept"] > 600
    assert r["false_reject_rate"] < 0.35
