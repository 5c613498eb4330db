"""The correction protocol's validation (companion.protocol) and the daemon's refusal of a bad model."""
import math
import subprocess
import sys

import pytest

from companion import protocol as pr
from companion.keys import Key


def test_that_each_key_code_parses_to_its_key():
    for key in Key:
        req = pr.parse_press(float(key), 12.0, 1.5, 0.0, 5.1)
        assert req == pr.PressRequest(key, 12, 1.5, None)


@pytest.mark.parametrize("p1, p2, p3, p4, reason", [
    (0.0, 1.0, 1.0, 0.0, pr.DenyReason.BAD_KEY), (7.0, 1.0, 1.0, 0.0, pr.DenyReason.BAD_KEY),
    (math.nan, 1.0, 1.0, 0.0, pr.DenyReason.BAD_KEY), (2.5, 1.0, 1.0, 0.0, pr.DenyReason.BAD_KEY),
    (1.0, math.nan, 1.0, 0.0, pr.DenyReason.BAD_SEQUENCE), (1.0, -1.0, 1.0, 0.0, pr.DenyReason.BAD_SEQUENCE),
    (1.0, 2.0 ** 24, 1.0, 0.0, pr.DenyReason.BAD_SEQUENCE), (1.0, 1.0, math.inf, 0.0, pr.DenyReason.BAD_TIME),
    (1.0, 1.0, -0.1, 0.0, pr.DenyReason.BAD_TIME), (1.0, 1.0, 99.0, 0.0, pr.DenyReason.BAD_TIME),
    (1.0, 1.0, 1.0, -3.0, pr.DenyReason.WRONG_FLIGHT)])
def test_that_bad_press_parameters_are_denied_with_a_reason(p1, p2, p3, p4, reason):
    out = pr.parse_press(p1, p2, p3, p4, 5.1)
    assert isinstance(out, pr.Denied) and out.reason == reason


def test_that_a_nan_press_time_means_the_arrival_time():
    assert pr.parse_press(3.0, 5.0, math.nan, math.nan, 5.1).t_s is None


def test_that_control_actions_parse_and_others_are_denied():
    assert [pr.parse_control(float(a)).action for a in pr.Action] == list(pr.Action)
    assert isinstance(pr.parse_control(6.0), pr.Denied) and isinstance(pr.parse_control(math.nan), pr.Denied)


def test_that_a_bad_filter_model_stops_the_daemon_with_exit_2(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    r = subprocess.run([sys.executable, "-m", "lfc.main", "companion", "--filter-model", str(bad), "--state",
                        str(tmp_path / "s.db"), "--vehicle", "udpin:127.0.0.1:0", "--gcs", "udpout:127.0.0.1:9"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "filter" in r.stderr and "--filter off" in r.stderr


def test_that_the_daemon_does_not_import_torch_or_matplotlib():
    code = ("import sys, companion.daemon, companion.link, companion.offboard, companion.store; "
            "print(any(m in sys.modules for m in ('torch', 'matplotlib', 'training')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stdout.strip() == "False"
