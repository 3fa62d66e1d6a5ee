"""The clients bench's on/off arithmetic on a known answer (the bench itself runs in ``settle
bench --only clients``, not in tests): synthetic log times at 30/s in off windows and 20/s in
on windows, spread over two jobs as the bench runs them back to back, give 30, 20 and a loss of
1/3, whatever the settle trim and the CPU figures; too few windows is an error, not a NaN."""

from __future__ import annotations

import numpy as np
import pytest

from services.bench.clients import _check_windows, _rates


def test_rates_split_experiments_and_cpu_by_window_across_jobs():
    windows, times, t = [], {"a": [], "b": []}, 1000.0
    for i in range(8):  # off, on, off, ... ; jobs a then b
        on, job = bool(i % 2), "a" if i < 4 else "b"
        rate = 20.0 if on else 30.0
        times[job].append(t + np.arange(0.0, 4.0, 1.0 / rate))
        # (start, end, on, service CPU s, worker CPU s, job)
        windows.append((t, t + 4.0, on, 0.4 if on else 0.3, 1.2 if on else 1.5, job))
        t += 4.0
        if i == 3:
            t += 7.0  # job b's start-up: no window there
    rates = _rates({k: np.concatenate(v) for k, v in times.items()}, windows, settle_s=0.5)
    (off, cpu_off, w_off, k_off), (on, cpu_on, w_on, k_on) = rates[False], rates[True]
    assert (k_off, k_on) == (4, 4)
    assert abs(off - 30.0) < 0.3 and abs(on - 20.0) < 0.3
    assert abs(1 - on / off - 1 / 3) < 0.02
    # 0.3 s of service CPU per 120 experiments off, 0.4 s per 80 on; workers 1.5 / 1.2 s
    assert abs(cpu_off - 2.5) < 1e-9 and abs(cpu_on - 5.0) < 1e-9
    assert abs(w_off - 12.5) < 1e-9 and abs(w_on - 15.0) < 1e-9


def test_too_few_windows_is_an_error_naming_the_counts():
    windows = [(0.0, 4.0, False, 0, 0, "a")] * 6 + [(4.0, 8.0, True, 0, 0, "a")] * 5
    with pytest.raises(RuntimeError, match="6 windows alone and 5 loaded.*6 of each"):
        _check_windows(windows, 6, "in 900 s")
    _check_windows(windows + [(8.0, 12.0, True, 0, 0, "a")], 6, "in 900 s")
