"""`lfc` as a user runs it (subprocess, the venv's entry point): exit codes and messages on bad input."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.system  # real sockets or processes

ROOT = Path(__file__).resolve().parents[2]
LFC = Path(sys.executable).parent / "lfc"


def _lfc(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    cmd = [str(LFC), *args] if LFC.exists() else [sys.executable, "-m", "lfc.main", *args]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)


def test_that_learn_with_a_broken_scenario_exits_2_naming_the_field(tmp_path):
    text = (ROOT / "companion" / "scenarios" / "paper.toml").read_text().replace("dt_s = 0.1", "dt_s = nan")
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
                                  ("--theta-star", "0,0,0.03,0.25"),
                                  ("--teacher", "eq6", "--eq6-presses", "0"),
                                  ("--teacher", "eq6", "--eq6-presses", "11"),
                                  ("--teacher", "eq6", "--eq6-presses", "two"),
                                  ("--eq6-presses", "2"),
                                  # 1e308 gave NaN eq. 6 scores and a run on them (found in review)
                                  ("--teacher", "eq6", "--theta-star=1e308,0,0.03,0.25")])
def test_that_bad_learn_arguments_exit_2(args):
    res = _lfc("learn", *args)
    assert res.returncode == 2 and "usage" in res.stderr


@pytest.mark.parametrize("subcommand", ["learn", "teacher", "demo", "train", "sitl"])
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


def _journal(path: Path) -> Path:
    from companion.daemon.store import Store

    s = Store(path)
    s.begin_flight(1, [0, 0, 0, 0.25], 1.0, 0, "converged", True, np.zeros((52, 13)), np.zeros((51, 4)))
    s.close()
    return path


@pytest.mark.parametrize("command", [["companion", "--filter", "off", "--state", "{db}"], ["report", "{db}"]])
@pytest.mark.parametrize("table", ["flights(a)", "meta(x)", "presses(x)"])
def test_that_a_foreign_sqlite_file_as_the_journal_exits_2_and_is_left_as_it_was(tmp_path, command, table):
    import sqlite3

    db = tmp_path / "foreign.db"
    con = sqlite3.connect(str(db))
    con.execute(f"CREATE TABLE {table}")
    con.commit()
    con.close()
    before = db.read_bytes()
    res = _lfc(*[a.format(db=db) for a in command])
    assert res.returncode == 2 and f"{db} is not an lfc journal" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr and db.read_bytes() == before


@pytest.mark.parametrize("under", ["file", "missing_root"])
def test_that_a_companion_state_path_that_cannot_be_made_exits_2_naming_it(tmp_path, under):
    (tmp_path / "file").write_text("not a folder")
    state = tmp_path / "file" / "x.db" if under == "file" else Path("/proc/no-such-dir/x.db")
    res = _lfc("companion", "--filter", "off", "--state", str(state))
    assert res.returncode == 2 and f"state file {state}: cannot create the folder" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr


@pytest.mark.parametrize("command", [["report", "{db}", "--out", "{out}"], ["demo", "--out", "{out}"],
                                     ["eval", "--quick", "--seeds", "1", "--out", "{out}"],
                                     ["train", "--n", "20", "--fresh", "1", "--out", "{out}/x.onnx"],
                                     ["train", "--n", "20", "--fresh", "1", "--out", "{tmp}/x.onnx",
                                      "--png", "{out}/x.png"]])
def test_that_an_output_path_under_a_regular_file_exits_2_before_any_work(tmp_path, command):
    # these ended in NotADirectoryError / FileExistsError, `lfc train` only after training
    if command[0] == "train":
        pytest.importorskip("torch")
        pytest.importorskip("onnx")
    (tmp_path / "file").write_text("not a folder")
    db = _journal(tmp_path / "s.db")
    out = tmp_path / "file" / "x"
    res = _lfc(*[a.format(db=db, out=out, tmp=tmp_path) for a in command], timeout=30)
    assert res.returncode == 2 and "error: cannot" in res.stderr and str(tmp_path / "file") in res.stderr, res.stderr
    assert "Traceback" not in res.stderr and not (tmp_path / "x.onnx").exists()


def test_that_report_with_an_unknown_scenario_exits_2_naming_it(tmp_path):
    res = _lfc("report", str(_journal(tmp_path / "s.db")), "--scenario", "nosuch", "--out", str(tmp_path))
    assert res.returncode == 2 and "nosuch" in res.stderr and "Traceback" not in res.stderr, res.stderr


@pytest.mark.parametrize("column, value, says", [("plan_x", "[1, 2, 3]", "plan_x"), ("flown", "[[1, 2]]", "flown"),
                                                ("theta", "[1, 2]", "theta has 2 weights, earlier flights 4"), ("theta", '"x"', "theta is corrupt")])
def test_that_report_on_a_damaged_flight_row_exits_2_naming_the_flight(tmp_path, column, value, says):
    # a 1-D plan or flown track, or thetas of different lengths, ended lfc report in a traceback (exit 1)
    import sqlite3

    from companion.daemon.store import Store

    db = _journal(tmp_path / "s.db")
    s = Store(db)
    s.begin_flight(2, [0, 0, 0.03, 0.25], 1.0, 1, "converged", True, np.zeros((52, 13)), np.zeros((51, 4)))
    s.close()
    con = sqlite3.connect(db)
    con.execute(f"UPDATE flights SET {column} = ? WHERE k = 2", (value,))
    con.commit()
    con.close()
    res = _lfc("report", str(db), "--out", str(tmp_path / "out"))
    assert res.returncode == 2 and "flight 2" in res.stderr and says in res.stderr, res.stderr
    assert "Traceback" not in res.stderr


def test_that_report_draws_a_version_1_journal_and_leaves_it_as_it_was(tmp_path):
    # lfc report opened the journal for writing: it migrated a version-1 file (and created a missing one)
    import sqlite3

    db = _journal(tmp_path / "s.db")
    con = sqlite3.connect(db)
    con.execute("ALTER TABLE flights DROP COLUMN decided_wall")  # version 1's flights table
    con.execute("ALTER TABLE cuts DROP COLUMN trust")  # and its cuts table
    con.execute("UPDATE schema_version SET version = 1")
    con.commit()
    con.close()
    before = db.read_bytes()
    res = _lfc("report", str(db), "--out", str(tmp_path / "out"))
    assert res.returncode == 0 and (tmp_path / "out" / "flight_01.png").is_file(), res.stderr
    assert db.read_bytes() == before


@pytest.mark.parametrize("timeout", ["-1", "0", "nan", "inf"])
def test_that_a_demo_timeout_that_is_not_a_positive_number_of_seconds_exits_2(tmp_path, timeout):
    # --timeout -1 started the three processes, stopped them at once and exited 1
    res = _lfc("demo", "--timeout", timeout, "--out", str(tmp_path / "demo"))
    assert res.returncode == 2 and "--timeout" in res.stderr, res.stderr
    assert not (tmp_path / "demo").exists()


@pytest.mark.parametrize("sql, says", [
    ("UPDATE flights SET theta = '[1e308, 0, 0, 0.25]'", "flight 1's theta is corrupt"),  # a numpy overflow warning
    ("UPDATE flights SET theta = '[0, 0, 0.25]'", "flight 1's theta is corrupt"),
    ("UPDATE flights SET success = 'yes'", "flight 1's success is corrupt"),  # resumed as learnt
])
def test_that_the_companion_refuses_a_journal_with_a_damaged_flight_and_leaves_it_as_it_is(tmp_path, sql, says):
    import sqlite3

    from companion.core.scenario import load_scenario
    from companion.daemon.store import Store

    db = tmp_path / "s.db"
    store = Store(db)
    for key, value in (("scenario", "paper"), ("cost", "4d"),
                       ("scenario_sha256", load_scenario("paper").fingerprint)):
        store.set_meta(key, value)
    store.begin_flight(1, [0, 0, 0.03, 0.25], 1.0, 0, "converged", True, np.zeros((52, 13)), np.zeros((51, 4)))
    store.close()
    con = sqlite3.connect(db)
    con.execute(sql)
    con.commit()
    con.close()
    before = db.read_bytes()
    res = _lfc("companion", "--filter", "off", "--state", str(db))
    assert res.returncode == 2 and says in res.stderr, res.stderr
    assert "Traceback" not in res.stderr and "RuntimeWarning" not in res.stderr
    assert db.read_bytes() == before


def test_that_a_journal_of_a_scenario_whose_numbers_changed_is_refused(tmp_path):
    # the same name is not the same task: the cuts of a journal were made on another scenario's plans
    from companion.daemon.store import Store

    db = tmp_path / "s.db"
    store = Store(db)
    for key, value in (("scenario", "paper"), ("cost", "4d"), ("scenario_sha256", "0" * 64)):
        store.set_meta(key, value)
    store.close()
    res = _lfc("companion", "--filter", "off", "--state", str(db))
    assert res.returncode == 2 and "session of another scenario 'paper'" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr


def _train_extra():
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    pytest.importorskip("matplotlib")


@pytest.mark.parametrize("png", ["curve.txt", "curve"])
def test_that_lfc_train_refuses_a_png_suffix_matplotlib_cannot_write_before_any_work(tmp_path, png):
    # --png curve.txt trained, exported, then ended in matplotlib's "Format 'txt' is not supported" (exit 1)
    _train_extra()
    out = tmp_path / "new" / "m.onnx"
    res = _lfc("train", "--n", "20", "--fresh", "1", "--out", str(out), "--png", str(tmp_path / "new" / png), timeout=30)
    assert res.returncode == 2 and f"--png {tmp_path / 'new' / png}" in res.stderr and "png, " in res.stderr, res.stderr
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("png", ["{tmp}/both.png", "{tmp}/sub/../both.png", "{tmp}/link/both.png"])
def test_that_lfc_train_refuses_out_and_png_naming_one_file(tmp_path, png):
    # the learning curve was written over the model, exit 0
    _train_extra()
    (tmp_path / "sub").mkdir()
    (tmp_path / "link").symlink_to(tmp_path)
    res = _lfc("train", "--n", "20", "--fresh", "1", "--out", str(tmp_path / "both.png"),
               "--png", png.format(tmp=tmp_path), "--json", timeout=30)
    assert res.returncode == 2 and "--out and --png name the same file" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr and res.stdout == "" and not (tmp_path / "both.png").exists()


@pytest.mark.parametrize("args", [("--n", "1000000000000"), ("--fresh", "1000000000000"), ("--n", "1000001"),
                                  ("--n", "19"), ("--fresh", "0")])
def test_that_lfc_train_n_and_fresh_out_of_their_limits_exit_2_before_any_work(tmp_path, args):
    # --n 1e12 ended in numpy's _ArrayMemoryError (exit 1)
    res = _lfc("train", *args, "--out", str(tmp_path / "new" / "m.onnx"), timeout=30)
    assert res.returncode == 2 and f"{args[0]} must be in" in res.stderr and args[1] in res.stderr, res.stderr
    assert "Traceback" not in res.stderr and not (tmp_path / "new").exists()
    help_text = _lfc("train", "--help").stdout
    assert "20..1,000,000" in help_text and "1..1,000,000" in help_text


def test_that_lfc_train_leaves_no_folder_it_made_when_a_later_check_fails(tmp_path):
    # the --out check made new/deeper/ and left it behind when --png was refused
    _train_extra()
    (tmp_path / "file").write_text("not a folder")
    res = _lfc("train", "--n", "20", "--fresh", "1", "--out", str(tmp_path / "new" / "deeper" / "m.onnx"),
               "--png", str(tmp_path / "file" / "c.png"), timeout=30)
    assert res.returncode == 2 and "cannot write --png" in res.stderr, res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_that_learn_on_a_scenario_plans_cannot_fly_exits_2_naming_the_region(tmp_path):
    # a region 2.5 m tall: plans keep 1.5 m off floor and ceiling, so the box inverted and every flight hovered
    text = (ROOT / "companion" / "scenarios" / "paper.toml").read_text()
    text = text.replace("z_m = [0.0, 20.0]", "z_m = [0.0, 2.5]").replace("[-16.0, 0.0, 4.0]", "[-16.0, 0.0, 1.0]")
    text = "gates = []\n" + text.replace("[16.0, 0.0, 16.0]", "[16.0, 0.0, 1.0]").split("[[gates]]")[0]
    path = tmp_path / "thin.toml"
    path.write_text(text)
    res = _lfc("learn", "--scenario", str(path), "--filter", "off", "--max-flights", "1")
    assert res.returncode == 2 and "leaves no room for plans" in res.stderr and "Traceback" not in res.stderr, res.stderr


def test_that_demo_max_flights_beyond_the_companions_limit_exits_2_before_starting(tmp_path):
    # the demo started sitl, the companion and the teacher, then said "no journal was written" (exit 1)
    res = _lfc("demo", "--max-flights", "20000", "--out", str(tmp_path / "demo"), timeout=30)
    assert res.returncode == 2 and "--max-flights in 1..10000" in res.stderr, res.stderr
    assert not (tmp_path / "demo").exists()


@pytest.mark.parametrize("length", [300, 245])
def test_that_lfc_train_refuses_an_out_name_too_long_before_any_work(tmp_path, length):
    # 300: OSError from is_dir (a traceback); 245: the check passed, then the temporary file's longer name
    # failed after the training. The name is now tried itself, and the temporary file's is short
    _train_extra()
    out = tmp_path / ("m" * length + ".onnx")
    res = _lfc("train", "--n", "20", "--fresh", "1", "--out", str(out), timeout=120)
    if length == 300:
        assert res.returncode == 2 and "File name too long" in res.stderr and "Traceback" not in res.stderr, res.stderr
        assert sorted(p.name for p in tmp_path.iterdir()) == []
    else:
        assert res.returncode == 0 and out.is_file(), res.stderr


@pytest.mark.parametrize("nested", ["foo = " + "[" * 1500 + "]" * 1500, "foo = " + "{a = " * 1500 + "1" + "}" * 1500])
def test_that_a_scenario_nested_too_deep_exits_2_not_a_recursion_traceback(tmp_path, nested):
    deep = tmp_path / "deep.toml"
    deep.write_text((ROOT / "companion" / "scenarios" / "paper.toml").read_text() + "\n" + nested + "\n")
    res = _lfc("learn", "--scenario", str(deep), "--filter", "off", "--max-flights", "1")
    assert res.returncode == 2 and "nested too deep" in res.stderr and "Traceback" not in res.stderr, res.stderr


def test_that_train_refuses_an_out_that_is_a_fifo_or_a_link_and_leaves_it(tmp_path):
    fifo, target = tmp_path / "pipe.onnx", tmp_path / "target.onnx"
    os.mkfifo(fifo)
    target.write_bytes(b"keep")
    link = tmp_path / "link.onnx"
    link.symlink_to(target)
    for out in (fifo, link):
        res = _lfc("train", "--out", str(out), "--n", "20", "--fresh", "1")
        if "'train' extra" in res.stderr:
            pytest.skip("the train extra is not installed")
        assert res.returncode == 2 and "not a regular file" in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert fifo.is_fifo() and link.is_symlink() and target.read_bytes() == b"keep"


def test_that_eval_refuses_more_workers_than_it_allows():
    res = _lfc("eval", "--workers", "1000", "--quick")
    assert res.returncode == 2 and "at most 64 worker" in res.stderr and "Traceback" not in res.stderr, res.stderr


def test_lfc_demo_refuses_out_of_range_numbers_before_it_starts_anything():
    import pytest

    from lfc.station.demo import build_parser

    for bad in (["--drag-ff", "nan"], ["--drag-ff", "99"], ["--setpoint-preview", "-1"], ["--speed", "0"],
                ["--slip-rate", "2"], ["--max-flights", "-3"]):
        with pytest.raises(SystemExit) as exit_:
            build_parser().parse_args(bad)
        assert exit_.value.code == 2, bad
    args = build_parser().parse_args(["--drag-ff", "0.7", "--speed", "5", "--max-flights", "4"])
    assert (args.drag_ff, args.speed, args.max_flights) == (0.7, 5.0, 4)
