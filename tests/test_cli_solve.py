"""fabric-solve: one JSON line, a SARSOP .policy file that reads back, exit code 2 naming the bad file."""

import json
import subprocess
import sys

import numpy as np
import pytest

from fabric_jax.models.io import load_model
from fabric_jax.solvers.cli import main
from fabric_jax.solvers.policy_io import read_policy

TIGER_SARSOP_LOWER = 19.3711  # benchmarks/README.md: SARSOP at b0 (upper 19.3721)

KEYS = {"model", "lower", "upper", "gap", "relative_gap", "n_alpha", "iterations", "converged", "seconds", "compile_seconds", "out",
        "policy_verified"}


@pytest.fixture(scope="module")
def tiger_run(bench_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("solve") / "tiger.policy"
    import io
    from contextlib import redirect_stdout

    buf = io.StringIO()
    with redirect_stdout(buf):
        # the deepest informed bound (the four-step delayed-state one, backed up twice below b0): the tests of this
        # run hold for it too; the default (--upper-delay auto) runs in test_memory_estimate_is_printed_before_the_solve
        rc = main([str(bench_dir / "Tiger.pomdp"), "--belief-points", "32", "--upper-delay", "4", "--upper-lookahead",
                   "2", "--out", str(out)])
    return rc, buf.getvalue(), out


def test_solves_tiger_and_prints_one_json_line(tiger_run, bench_dir):
    rc, stdout, out = tiger_run
    assert rc == 0
    lines = stdout.splitlines()
    assert len(lines) == 1
    rec = json.loads(lines[0])
    assert set(rec) == KEYS
    assert rec["converged"] and rec["policy_verified"] and rec["out"] == str(out)
    assert rec["lower"] <= rec["upper"] and rec["gap"] == pytest.approx(rec["upper"] - rec["lower"])
    assert rec["relative_gap"] == pytest.approx(rec["gap"] / abs(rec["lower"]))
    # the bounds bracket SARSOP's value (within float32 rounding)
    assert rec["lower"] - 1e-3 <= TIGER_SARSOP_LOWER <= rec["upper"] + 1e-3
    assert rec["gap"] <= 1e-3 * abs(rec["upper"]) + 1e-4
    assert rec["iterations"] > 0 and rec["n_alpha"] >= 3


def test_written_policy_reads_back_with_the_reported_lower_bound(tiger_run, bench_dir):
    rc, stdout, out = tiger_run
    rec = json.loads(stdout)
    model = load_model(bench_dir / "Tiger.pomdp")
    pol = read_policy(out, model=model)
    assert pol.alphas.shape == (rec["n_alpha"], 2)
    assert float(pol.lower) == pytest.approx(rec["lower"], rel=1e-6)
    # listening is the best first action in Tiger
    k = int(np.argmax(pol.alphas @ np.asarray(model.b0)))
    assert model.actions[int(pol.actions[k])] == "listen"


def test_bad_model_file_exits_2_naming_file_and_line(reference_dir, tmp_path, capsys):
    bad = reference_dir / "malformed" / "beginner_tired_collaborative_typo.POMDPx"
    assert main([str(bad), "--out", str(tmp_path / "x.policy")]) == 2
    cap = capsys.readouterr()
    assert cap.out == ""
    assert "beginner_tired_collaborative_typo.POMDPx:127" in cap.err and "'0s'" in cap.err
    assert not (tmp_path / "x.policy").exists()


@pytest.mark.parametrize(
    "argv, pattern",
    [
        (["{tmp}/missing.pomdp"], "missing.pomdp: no such model file"),
        (["{tmp}/model.txt"], r"model.txt.*unknown model file suffix"),
        (["{bench}/Tiger.pomdp", "--time-limit", "-1"], r"--time-limit -1"),
        (["{bench}/Tiger.pomdp", "--belief-points", "zero"], r"invalid int value"),
    ],
)
def test_bad_arguments_exit_2_with_a_message(argv, pattern, tmp_path, bench_dir, capsys):
    (tmp_path / "model.txt").write_text("discount: 0.9\n")
    argv = [a.format(tmp=tmp_path, bench=bench_dir) for a in argv]
    assert main(argv) == 2
    cap = capsys.readouterr()
    assert cap.out == ""
    import re

    assert re.search(pattern, cap.err), cap.err


def test_mdp_file_exits_2_saying_it_is_not_a_pomdp(reference_dir, tmp_path, capsys):
    mdp = reference_dir / "robot_models" / "user_study" / "exp1_reactive.pomdpx"
    assert main([str(mdp), "--time-limit", "1", "--out", str(tmp_path / "r.policy")]) == 2
    cap = capsys.readouterr()
    assert cap.out == "" and "exp1_reactive.pomdpx" in cap.err and "MDP" in cap.err
    assert not (tmp_path / "r.policy").exists()


def test_module_entry_point_with_time_limit(bench_dir, tmp_path):
    out = tmp_path / "tiger_x.policy"
    proc = subprocess.run(
        [sys.executable, "-m", "fabric_jax.solvers.cli", str(bench_dir / "Tiger.pomdpx"),
         "--time-limit", "0.001", "--belief-points", "16", "--out", str(out)],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 1
    rec = json.loads(lines[0])
    # a 1 ms limit (counted after compilation) allows one iteration: not converged, but a valid policy
    assert not rec["converged"] and rec["iterations"] == 1 and rec["policy_verified"]
    assert rec["compile_seconds"] is not None and 0 < rec["compile_seconds"] <= rec["seconds"]
    assert read_policy(out).alphas.shape[0] == rec["n_alpha"]


def test_memory_limit_too_small_exits_2_before_solving(bench_dir, tmp_path, capsys):
    out = tmp_path / "h.policy"
    assert main([str(bench_dir / "Hallway.pomdp"), "--memory-limit", "1MB", "--out", str(out)]) == 2
    cap = capsys.readouterr()
    assert cap.out == "" and "Hallway.pomdp" in cap.err and "memory limit" in cap.err and "--belief-points" in cap.err
    assert not out.exists()
    assert main([str(bench_dir / "Tiger.pomdp"), "--memory-limit", "lots"]) == 2
    assert "--memory-limit" in capsys.readouterr().err


def test_memory_estimate_is_printed_before_the_solve(bench_dir, tmp_path, capsys):
    out = tmp_path / "t.policy"
    assert main([str(bench_dir / "Tiger.pomdp"), "--belief-points", "16", "--memory-limit", "512MiB",
                 "--out", str(out)]) == 0
    cap = capsys.readouterr()
    assert "estimated peak" in cap.err and "of 512 MiB allowed" in cap.err
    assert json.loads(cap.out)["policy_verified"]


def test_max_belief_points_below_the_start_is_refused(bench_dir, capsys):
    assert main([str(bench_dir / "Tiger.pomdp"), "--belief-points", "32", "--max-belief-points", "16"]) == 2
    assert "--max-belief-points 16" in capsys.readouterr().err


def test_upper_delay_4_is_refused_with_its_size_where_it_does_not_fit(tmp_path, capsys):
    """The user-study A-POMDP's four-step table (2.9e8 values, ~5 GB to build) under --memory-limit 2GB: exit 2 naming
    it, before any compile (the solve with --upper-delay 4 runs in the tiger_run fixture)."""
    from fabric_jax.models.cassandra import write_pomdp
    from fabric_jax.models.library import base_apomdp

    us = tmp_path / "user_study.pomdp"
    write_pomdp(base_apomdp("user_study"), us)
    assert main([str(us), "--upper-delay", "4", "--memory-limit", "2GB", "--out", str(tmp_path / "u.policy")]) == 2
    cap = capsys.readouterr()
    assert cap.out == "" and "4-step delayed-state table has 2.88e+08 values" in cap.err and "--upper-delay" in cap.err
    assert not (tmp_path / "u.policy").exists()
