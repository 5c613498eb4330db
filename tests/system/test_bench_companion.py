"""The companion benchmark (`lfc bench --only companion`): real `lfc sitl --speed 1` and
`lfc companion` processes; the issue's goals are asserted."""
import pytest

from lfc import bench_companion

pytestmark = pytest.mark.system


def test_that_the_companion_meets_its_stream_memory_and_start_up_goals():
    r = bench_companion.run()
    print(r)
    assert r["flight_presses"]["acked"] == r["flight_presses"]["sent"] == 3
    replan = r["setpoint_interval_ms"]["replan"]
    assert replan["n"] >= 5 and 19.0 <= replan["median"] <= 21.0
    assert replan["p99"] <= bench_companion.GOALS["setpoint_p99_ms"], r
    assert r["setpoint_interval_ms"]["run"]["p99"] <= bench_companion.GOALS["setpoint_p99_ms"], r
    assert r["rss_peak_mb"] <= bench_companion.GOALS["rss_mb"], r
    assert r["startup_to_first_heartbeat_s"] <= bench_companion.GOALS["startup_s"], r
    assert r["ok"] and r["companion_exit"] in (0, 1)
