import json
import os
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import ROOT

from coordinator.experiment import ExperimentConfig, ExperimentJob
from coordinator.outputs import sem
from coordinator.service import Coordinator, OutputFolderError

FIXTURE = os.path.join(os.path.dirname(__file__), "fixtures", "reference_first_generation.json")


def small(**kw):
    d = dict(problem="viapoint", spaces=["joint", "cartesian-approx"], runs=2, episodes=50, popsize=21)
    d.update(kw)
    return ExperimentConfig(**d)


def run_in_process(cfg, out, resume=False, stop_after=None, engines=0):
    coord = Coordinator(cfg, str(out), resume=resume, progress=False, engines=engines)
    if stop_after is not None:
        original = coord.handle_result
        count = [0]

        def counting(result, *lease):
            count[0] += 1
            if count[0] >= stop_after:
                coord.stop_requested.set()
            return original(result, *lease)

        coord.handle_result = counting
    status = coord.run_in_process()
    return coord.finish(status), coord


def table(out):
    return pq.read_table(os.path.join(out, "episodes.parquet")).to_pydict()


def test_in_process_experiment_outputs(tmp_path):
    data, coord = run_in_process(small(), tmp_path)
    assert data["status"] == "done" and data["episodes"] == 2 * 2 * 50
    t = table(tmp_path)
    assert set(t) >= {"problem", "space", "run", "generation", "candidate", "episode", "reward", "best_so_far",
                      "status", "worker", "eval_seconds"}
    for space in ("joint", "cartesian-approx"):
        for run in (0, 1):
            rows = [i for i in range(len(t["reward"])) if t["space"][i] == space and t["run"][i] == run]
            episodes = [t["episode"][i] for i in rows]
            assert episodes == list(range(1, 51))
            # 21 + 21 + 8: the last generation stops at the budget
            assert [t["generation"][i] for i in rows].count(2) == 8
            rewards = np.array([t["reward"][i] for i in rows])
            np.testing.assert_array_equal([t["best_so_far"][i] for i in rows], np.maximum.accumulate(rewards))
    # the summary's statistics are those of the table
    best50 = [t["best_so_far"][i] for i in range(len(t["reward"])) if t["space"][i] == "joint" and
              t["episode"][i] == 50]
    s = json.load(open(tmp_path / "summary.json"))
    assert s["spaces"]["joint"]["best_so_far"]["50"]["mean"] == pytest.approx(np.mean(best50), rel=1e-12)
    assert s["spaces"]["joint"]["best_so_far"]["50"]["sem"] == pytest.approx(sem(best50), rel=1e-12)
    assert s["options"]["runs"] == 2 and "numpy" in s["versions"]


def test_first_generation_matches_the_reference():
    cases = json.load(open(FIXTURE))["cases"]
    for problem in ("viapoint", "obstacle"):
        cfg = ExperimentConfig(problem=problem, spaces=["joint"], runs=1, episodes=21)
        exp = ExperimentJob(cfg)
        (state,) = exp.runs.values()
        rewards = [exp.problems["joint"].evaluate(x) for x in state.X]
        # the reference preset starts from C = I exactly, so the first generation is the reference's samples
        np.testing.assert_allclose(rewards, cases[f"{problem}/joint"]["rewards"], rtol=1e-9)


def test_resume_gives_identical_results(tmp_path):
    cfg = small(runs=2, episodes=63)
    full, _ = run_in_process(cfg, tmp_path / "full")
    part, coord = run_in_process(cfg, tmp_path / "part", stop_after=100)
    assert part["status"] == "interrupted" and part["episodes"] < full["episodes"]
    resumed, _ = run_in_process(cfg, tmp_path / "part", resume=True)
    assert resumed["status"] == "done"
    a, b = table(tmp_path / "full"), table(tmp_path / "part")
    assert a["reward"] == b["reward"] and a["episode"] == b["episode"]


def test_resume_accumulates_the_summary_and_continues_the_recording(tmp_path):
    cfg = small(runs=1, episodes=63, spaces=["joint"])
    coord = Coordinator(cfg, str(tmp_path), progress=False, record=True)
    original, count = coord.handle_result, [0]

    def counting(result, *lease):
        count[0] += 1
        if count[0] >= 30:
            coord.stop_requested.set()
        return original(result, *lease)

    coord.handle_result = counting
    first = coord.finish(coord.run_in_process())
    assert first["status"] == "interrupted" and first["processes"] == 1
    size = os.path.getsize(tmp_path / "recording.rrd")
    coord = Coordinator(cfg, str(tmp_path), resume=True, progress=False, record=True)
    second = coord.finish(coord.run_in_process())
    assert second["status"] == "done" and second["processes"] == 2 and second["episodes"] == 63
    assert second["wall_seconds"] >= first["wall_seconds"] + second["this_process"]["wall_seconds"] - 1e-9
    assert second["this_process"]["episodes"] == 63 - first["episodes"]
    assert second["counters"]["accepted"] == first["counters"]["accepted"] + second["this_process"]["counters"][
        "accepted"]
    # the first process's recording is kept; the second continues it in a new file of the same recording
    assert os.path.getsize(tmp_path / "recording.rrd") == size
    from rerun.chunk import RrdReader

    episodes = set()
    for path in ("recording.rrd", "recording.2.rrd"):
        reader = RrdReader(str(tmp_path / path))
        for chunk in reader.stream().collect().stream():
            if chunk.entity_path == "/learning/joint/mean":
                rb = chunk.to_record_batch()
                if "episode" in rb.schema.names:
                    episodes.update(rb.column("episode").to_pylist())
    assert episodes == set(range(1, 64))  # the band over both files covers every episode exactly once


def test_torn_journal_tail_is_ignored(tmp_path):
    cfg = small(runs=1, episodes=42, spaces=["joint"])
    full, _ = run_in_process(cfg, tmp_path / "full")
    run_in_process(cfg, tmp_path / "part", stop_after=30)
    with open(tmp_path / "part" / "checkpoint.journal", "ab") as f:
        f.write(b"AXJ1\x10\x00\x00\x00garbage")  # a record cut off by a crash
    run_in_process(cfg, tmp_path / "part", resume=True)
    assert table(tmp_path / "full")["reward"] == table(tmp_path / "part")["reward"]


def test_output_folder_protection(tmp_path):
    cfg = small(runs=1, episodes=21, spaces=["joint"])
    run_in_process(cfg, tmp_path)
    before = (tmp_path / "checkpoint.journal").read_bytes()
    with pytest.raises(OutputFolderError, match="already holds this experiment"):
        Coordinator(cfg, str(tmp_path), progress=False)
    with pytest.raises(OutputFolderError, match="not this one"):
        Coordinator(small(runs=2, episodes=21, spaces=["joint"]), str(tmp_path), resume=True, progress=False)
    with pytest.raises(OutputFolderError, match="no experiment journal"):
        Coordinator(cfg, str(tmp_path / "empty"), resume=True, progress=False)
    assert (tmp_path / "checkpoint.journal").read_bytes() == before


def test_bad_options():
    for kw, match in [(dict(problem="juggling"), "Unknown problem"), (dict(spaces=["task"]), "Unknown policy space"),
                      (dict(runs=0), "runs"), (dict(episodes=-5), "episodes"), (dict(popsize=1), "popsize"),
                      (dict(overrides={"nonsense": 1}), "Unknown viapoint setting"),
                      (dict(spaces=["joint", "joint"]), "twice")]:
        with pytest.raises(ValueError, match=match):
            small(**kw).validate()


@pytest.mark.slow
@pytest.mark.parametrize("args,message", [
    (["--problem", "juggling"], "invalid choice: 'juggling'"),
    (["--problem", "viapoint", "--episodes", "0"], "episodes"),
    (["--problem", "viapoint", "--space", "task-space"], "invalid choice: 'task-space'"),
    (["--problem", "viapoint", "--runs", "-1"], "runs"),
    (["--problem", "viapoint", "--set", "space=joint"], "use --space"),
    (["--problem", "viapoint", "--set", "problem=obstacle"], "use --problem"),
    (["--problem", "viapoint", "--set", "penalty_vel=[1, 2]"], "penalty_vel"),
    (["--problem", "viapoint", "--log-level", "bogus"], "invalid --log-level 'BOGUS'"),
    (["--problem", "viapoint", "--cma", "textbook"], "invalid choice: 'textbook'"),
])
def test_cli_bad_input_exits_with_2(tmp_path, args, message):
    proc = subprocess.run([sys.executable, "-m", "coordinator", "run", *args, "--workers", "0", "--out",
                           str(tmp_path / "o")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert "Traceback" not in proc.stderr and "error:" in lines[-1] and message in lines[-1]  # says what is wrong
    assert len(lines) == 1, lines  # in one line
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_cli_out_that_is_a_file_exits_with_2(tmp_path):
    target = tmp_path / "a-file"
    target.write_text("not a folder")
    proc = subprocess.run([sys.executable, "-m", "coordinator", "run", "--problem", "viapoint", "--workers", "0",
                           "--out", str(target)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "is a file" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("umask", [0o000, 0o022, 0o077])
def test_output_modes_do_not_depend_on_the_umask(tmp_path, umask):
    from approxik.analysis import report

    old = os.umask(umask)
    try:
        out = tmp_path / "new" / "o"
        run_in_process(small(runs=1, episodes=21, spaces=["joint"]), out)
        report(str(out))
    finally:
        os.umask(old)
    for name in ("episodes.parquet", "summary.json", "best.npz", "report.md", "learning_curves.png",
                 "learning_curves.svg"):
        assert os.stat(out / name).st_mode & 0o777 == 0o644, name  # readable by everyone, writable by the owner
    for folder in (tmp_path / "new", out):
        assert os.stat(folder).st_mode & 0o777 == 0o755, folder
    assert os.stat(out / "checkpoint.journal").st_mode & 0o777 == 0o600  # it holds the verification secret


def test_report_never_writes_through_a_planted_symlink(tmp_path):
    from approxik.analysis import report

    out = tmp_path / "o"
    run_in_process(small(runs=1, episodes=21, spaces=["joint"]), out)
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    (out / "report.md").symlink_to(victim)
    with pytest.raises(OSError):
        report(str(out))
    assert victim.read_text() == "keep me"


@pytest.mark.slow
def test_cli_refuses_a_folder_with_another_experiment(tmp_path):
    out = str(tmp_path / "o")
    base = [sys.executable, "-m", "coordinator", "run", "--problem", "viapoint", "--space", "joint", "--runs", "1",
            "--workers", "0", "--no-progress", "--out", out]
    assert subprocess.run(base + ["--episodes", "21"], cwd=ROOT, capture_output=True, timeout=120).returncode == 0
    before = open(os.path.join(out, "episodes.parquet"), "rb").read()
    proc = subprocess.run(base + ["--episodes", "42"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "not this one" in proc.stderr
    assert open(os.path.join(out, "episodes.parquet"), "rb").read() == before


def _flip_byte(path, where):
    """Flip the journal byte at ``where(size)``; returns the damaged file's bytes."""
    data = bytearray(path.read_bytes())
    data[where(len(data))] ^= 0xFF
    path.write_bytes(bytes(data))
    return bytes(data)


def _interrupted_and_full(cfg, tmp_path):
    """The experiment run to its end in tmp_path/full and stopped after 70 results in tmp_path/part; returns the
    interrupted run's journal.
    """
    run_in_process(cfg, tmp_path / "full")
    run_in_process(cfg, tmp_path / "part", stop_after=70)
    return tmp_path / "part" / "checkpoint.journal"


def test_damaged_journal_refuses_resume_unless_repaired(tmp_path):
    cfg = small(runs=1, episodes=84, spaces=["joint"])
    path = _interrupted_and_full(cfg, tmp_path)
    from coordinator.journal import scan_journal

    records, end, _ = scan_journal(str(path))
    assert len(records) >= 3
    before = _flip_byte(path, lambda n: n // 3)  # one flipped byte in a record in the middle
    with pytest.raises(OutputFolderError, match=r"damaged at byte \d+: \d+ intact record"):
        Coordinator(cfg, str(tmp_path / "part"), resume=True, progress=False)
    assert path.read_bytes() == before  # nothing was truncated
    coord = Coordinator(cfg, str(tmp_path / "part"), resume=True, progress=False, repair_journal=True)
    coord.finish(coord.run_in_process())
    assert (tmp_path / "part" / "checkpoint.journal.damaged-1").read_bytes() == before
    assert table(tmp_path / "full")["reward"] == table(tmp_path / "part")["reward"]


def test_a_complete_last_record_with_a_bad_checksum_is_damage_not_a_torn_write(tmp_path):
    cfg = small(runs=1, episodes=84, spaces=["joint"])
    path = _interrupted_and_full(cfg, tmp_path)
    before = _flip_byte(path, lambda n: n - 3)  # inside the last record's payload: its length is all there
    with pytest.raises(OutputFolderError, match="complete but its checksum does not match"):
        Coordinator(cfg, str(tmp_path / "part"), resume=True, progress=False)
    assert path.read_bytes() == before
    coord = Coordinator(cfg, str(tmp_path / "part"), resume=True, progress=False, repair_journal=True)
    coord.finish(coord.run_in_process())
    assert table(tmp_path / "full")["reward"] == table(tmp_path / "part")["reward"]


def test_repair_never_makes_a_folder_worse(tmp_path):
    cfg = small(runs=1, episodes=84, spaces=["joint"])
    run_in_process(cfg, tmp_path, stop_after=70)
    path = tmp_path / "checkpoint.journal"
    before = _flip_byte(path, lambda n: 20)  # inside the header record
    with pytest.raises(OutputFolderError, match="cannot be repaired: its header record"):
        Coordinator(cfg, str(tmp_path), resume=True, progress=False, repair_journal=True)
    assert path.read_bytes() == before  # not cut to 0 bytes


def test_an_inconsistent_journal_says_what_to_do(tmp_path):
    from coordinator.journal import Journal, scan_journal

    cfg = small(runs=1, episodes=84, spaces=["joint"])
    run_in_process(cfg, tmp_path, stop_after=70)
    path = tmp_path / "checkpoint.journal"
    records, end, _ = scan_journal(str(path))
    journal = Journal(str(path), end)
    journal.append([r for r in records if "space" in r][-1])  # a generation's record twice
    journal.close()
    before = path.read_bytes()
    with pytest.raises(OutputFolderError, match="not a consistent journal of this experiment .*another --out"):
        Coordinator(cfg, str(tmp_path), resume=True, progress=False)
    assert path.read_bytes() == before


def test_results_without_their_journal_are_named(tmp_path):
    cfg = small(runs=1, episodes=21, spaces=["joint"])
    run_in_process(cfg, tmp_path)
    (tmp_path / "checkpoint.journal").unlink()
    with pytest.raises(OutputFolderError, match="holds results .* but no journal"):
        Coordinator(cfg, str(tmp_path), progress=False)


def test_the_summary_counts_processes_that_were_killed(tmp_path, monkeypatch):
    # a process killed before it wrote its summary left its counters and wall time in the journal
    from coordinator.folder import OutputFolder

    monkeypatch.setattr(OutputFolder, "PROCESS_RECORD_S", 0.0)  # a process record with every generation
    cfg = small(runs=1, episodes=84, spaces=["joint"])
    killed = Coordinator(cfg, str(tmp_path), progress=False)
    original, count = killed.handle_result, [0]

    class Killed(BaseException):
        pass

    def dying(result, *lease):
        count[0] += 1
        if count[0] > 42:  # two generations journaled, then the process "dies" (no finish, no summary)
            raise Killed
        return original(result, *lease)

    killed.handle_result = dying
    with pytest.raises(Killed):
        killed.run_in_process()
    killed.release()
    assert not (tmp_path / "summary.json").exists()
    data, _ = run_in_process(cfg, tmp_path, resume=True)
    assert data["status"] == "done" and data["processes"] == 2
    assert data["counters"]["accepted"] == 84  # 42 by the killed process, 42 by this one
    assert data["this_process"]["counters"]["accepted"] == 42
    assert data["wall_seconds"] > data["this_process"]["wall_seconds"]
    # a third process after a clean finish adds nothing twice
    again, _ = run_in_process(cfg, tmp_path, resume=True)
    assert again["processes"] == 3 and again["counters"]["accepted"] == 84


def test_disk_errors_name_the_file_and_say_how_to_continue(tmp_path, capsys):
    import errno

    from coordinator import options
    from coordinator.journal import DiskError

    cfg = small(runs=1, episodes=42, spaces=["joint"])
    coord = Coordinator(cfg, str(tmp_path), progress=False)

    class Full:
        closed = False

        def write(self, data):
            raise OSError(errno.ENOSPC, "No space left on device")

        flush = fileno = close = lambda self: None

    coord.journal._f = Full()
    with pytest.raises(DiskError, match="cannot write the journal .*checkpoint.journal: No space left"):
        coord.run_in_process()

    class Parser:
        prog = "approxik run"

    coord = Coordinator(cfg, str(tmp_path / "b"), progress=False)
    coord.journal._f = Full()
    assert options.serve_and_finish(Parser(), coord, coord.run_in_process) == options.EXIT_ERROR
    err = capsys.readouterr().err
    assert "No space left on device" in err and "--resume" in err and "checkpoint.journal" in err
