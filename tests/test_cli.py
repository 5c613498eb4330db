"""`lfc` as a user runs it (subprocess, the venv's entry point): exit codes and messages on bad input."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LFC = Path(sys.executable).parent / "lfc"


def _lfc(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    cmd = [str(LFC), *args] if LFC.exists() else [sys.executable, "-m", "lfc.main", *args]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)


def test_that_learn_with_a_broken_scenario_exits_2_naming_the_field(tmp_path):
    text = (ROOT / "scenarios" / "paper.toml").read_text().replace("dt_s = 0.1", "dt_s = nan")
    broken = tmp_path / "broken.toml"
    broken.write_text(text)
    res = _lfc("learn", "--scenario", str(broken), "--filter", "off", "--max-flights", "1")
    assert res.returncode == 2, res.stderr
    assert "dt_s" in res.stderr and "Traceback" not in res.stderr


def test_that_learn_with_a_missing_scenario_exits_2(tmp_path):
    res = _lfc("learn", "--scenario", str(tmp_path / "missing.toml"), "--filter", "off")
    assert res.returncode == 2 and "not found" in res.stderr


def test_that_an_unknown_subcommand_exits_2():
    res = _lfc("fly-to-the-moon")
    assert res.returncode == 2 and "unknown subcommand" in res.stderr


@pytest.mark.parametrize("args", [("--slip-rate", "2"), ("--slip-rate", "nan?"), ("--cost", "5d"),
                                  ("--max-flights", "0"), ("--no-such-option",),
                                  ("--teacher", "eq6", "--theta-star", "0,0,0.03"),
                                  ("--teacher", "eq6", "--theta-star", "0,0,nan,0.25"),
                                  ("--theta-star", "0,0,0.03,0.25")])
def test_that_bad_learn_arguments_exit_2(args):
    res = _lfc("learn", *args)
    assert res.returncode == 2 and "usage" in res.stderr


@pytest.mark.parametrize("subcommand", ["learn", "teacher", "demo", "train"])
@pytest.mark.parametrize("seed", ["-1", "7.5"])
def test_that_every_seed_option_rejects_what_numpy_cannot_seed_with_exit_2(subcommand, seed):
    # a negative seed used to reach numpy's SeedSequence and end in a traceback (exit 1)
    res = _lfc(subcommand, "--seed", seed)
    assert res.returncode == 2, res.stderr
    assert "--seed" in res.stderr and "Traceback" not in res.stderr


def test_that_learn_help_exits_0():
    res = _lfc("learn", "--help")
    assert res.returncode == 0 and "--scenario" in res.stdout


def test_that_lfc_help_lists_the_subcommands():
    res = _lfc("--help")
    assert res.returncode == 0 and "learn" in res.stdout and "bench" in res.stdout


def test_that_bench_json_prints_one_object_last():
    import json

    res = _lfc("bench", "--only", "filter", "--json")
    assert res.returncode == 0, res.stderr
    result = json.loads(res.stdout.strip().splitlines()[-1])
    assert set(result) == {"filter"} and result["filter"]["decision_us"]["median"] > 0


def test_that_bench_rejects_an_unknown_part():
    res = _lfc("bench", "--only", "core,warp")
    assert res.returncode == 2 and "warp" in res.stderr


@pytest.mark.parametrize("command", [["companion", "--state", "{tmp}/s.db", "--vehicle-signing-key", "{key}"],
                                     ["companion", "--state", "{tmp}/s.db", "--signing-key", "{key}"],
                                     ["sitl", "--signing-key", "{key}"]])
def test_that_a_missing_or_empty_signing_key_file_exits_2_naming_it(tmp_path, command):
    for key in (tmp_path / "missing.key", tmp_path / "empty.key"):
        if key.name == "empty.key":
            key.write_bytes(b"  \n")
        res = _lfc(*[a.format(tmp=tmp_path, key=key) for a in command])
        assert res.returncode == 2 and f"signing key {key}" in res.stderr, res.stderr
