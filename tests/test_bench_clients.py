"""The clients bench's on/off arithmetic on a known answer (the bench itself runs in ``settle
bench --only clients``, not in tests): synthetic log times at 30/s in off windows and 20/s in
on windows give 30, 20 and a loss of 1/3, whatever the settle trim and the CPU figures."""

from __future__ import annotations

import numpy as np

from services.bench.clients import _rates


def test_rates_split_experiments_and_cpu_by_window():
    windows, times, t = [], [], 1000.0
    for i in range(7):  # off, on, off, ... ; the last window (job end) is left out
        on = bool(i % 2)
        rate = 20.0 if on else 30.0
        times.append(t + np.arange(0.0, 4.0, 1.0 / rate))
        windows.append((t, t + 4.0, on, 0.4 if on else 0.3))  # CPU s in the window
        t += 4.0
    rates = _rates(np.concatenate(times), windows, settle_s=0.5)
    (off, cpu_off, k_off), (on, cpu_on, k_on) = rates[False], rates[True]
    assert (k_off, k_on) == (3, 3)
    assert abs(off - 30.0) < 0.3 and abs(on - 20.0) < 0.3
    assert abs(1 - on / off - 1 / 3) < 0.02
    # 0.3 s of CPU per 120 experiments off, 0.4 s per 80 on
    assert abs(cpu_off - 2.5) < 1e-9 and abs(cpu_on - 5.0) < 1e-9
