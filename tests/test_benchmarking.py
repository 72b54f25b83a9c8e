"""runtime.benchmarking: the timing arithmetic (an injected clock, no timed test) and emit's one
JSON line."""

from __future__ import annotations

import datetime
import json

import numpy as np
import pytest

from tdcnet_jax.runtime import benchmarking


def fake_clock(readings):
    values = iter(readings)
    return lambda: next(values)


def test_time_calls_times_only_the_timed_calls_with_the_given_clock():
    calls = []
    # Three timed calls of 0.5 s, 2.0 s and 1.0 s; the warm-up calls read no clock.
    timing = benchmarking.time_calls(lambda: calls.append(1), warmup=2, iters=3,
                                     clock=fake_clock([10.0, 10.5, 20.0, 22.0, 30.0, 31.0]))
    assert len(calls) == 5
    assert timing.seconds == (0.5, 2.0, 1.0)
    assert timing.median == 1.0
    assert timing.min == 0.5
    assert timing.total == 3.5
    assert timing.median_ms == 1000.0
    assert timing.per_second(8) == 8.0
    assert timing.minor_page_faults == () and timing.system_s == ()


def test_time_calls_median_of_an_even_count_and_the_usage_per_call():
    usage = fake_clock([(100, 1.0), (130, 1.5), (130, 1.5), (150, 1.75),
                        (150, 1.75), (250, 2.0), (250, 2.0), (260, 4.0)])
    timing = benchmarking.time_calls(lambda: None, iters=4, usage=True, read_usage=usage,
                                     clock=fake_clock([0.0, 4.0, 5.0, 6.0, 7.0, 10.0,
                                                       11.0, 13.0]))
    assert timing.seconds == (4.0, 1.0, 3.0, 2.0)
    assert timing.median == 2.5
    assert timing.min == 1.0
    assert timing.minor_page_faults == (30, 20, 100, 10)
    assert timing.system_s == (0.5, 0.25, 0.25, 2.0)
    assert timing.median_minor_page_faults == 25.0
    assert timing.median_system_s == 0.375


def test_time_calls_needs_a_timed_call():
    with pytest.raises(ValueError, match="iters"):
        benchmarking.time_calls(lambda: None, iters=0)


def test_emit_prints_exactly_one_json_line_with_the_machine(capsys):
    figures = {"img_per_s": np.float32(2.5), "step_s_all": np.array([0.25, 0.5]),
               "rows": {1: 3.0}, "label": "two\nlines"}
    returned = benchmarking.emit("train_step", figures)
    out = capsys.readouterr().out
    assert out.endswith("\n") and out.count("\n") == 1
    line = json.loads(out)
    assert line == returned
    assert set(line) == {"benchmark", "machine", "figures", "date"}
    assert line["benchmark"] == "train_step"
    assert line["figures"] == {"img_per_s": 2.5, "step_s_all": [0.25, 0.5], "rows": {"1": 3.0},
                               "label": "two\nlines"}
    assert datetime.date.fromisoformat(line["date"])
    m = line["machine"]
    for key in ("cpu", "cores", "load_average", "backend", "device_kind", "devices", "jax",
                "jaxlib"):
        assert m[key] not in (None, ""), key
    assert m["cores"] >= 1 and m["devices"] >= 1
    assert isinstance(m["cpu"], str) and isinstance(m["device_kind"], str)


def test_memory_readings_are_positive_numbers():
    assert benchmarking.peak_rss_mib() > 0
    assert benchmarking.current_rss_mib() > 0
    faults, system_s = benchmarking.process_usage()
    assert faults > 0 and system_s >= 0
